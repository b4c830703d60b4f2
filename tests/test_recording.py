"""Recording (vsgate.recording): a real execution on simulated CiA 402 drives (drivers.sim.drive.SimArm) on a
python-can virtual bus, real canopen master and streamer, recorded to a candump log + JSON sidecar; read back
with python-can's LogReader and vsgate's decoder; every kind of bad file refused with a message naming it;
retention; plan files. Deterministic: drivers.sim.clock.Lockstep (manual clock), no wall-clock assertion.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import shutil

import can
import numpy as np
import pytest

from drivers.cia402_objects import RPDO1_STRUCT, TPDO1_STRUCT, Sync, rpdo1_cob_id, tpdo1_cob_id
from drivers.sim.clock import Lockstep
from vsgate.streaming.session import DriveSession
from vsgate.errors import RequestError
from vsgate.profile import load_profile
from vsgate.recording.decode import decode_cycles
from vsgate.recording.format import DEFAULT_KEEP, SIDECAR_FORMAT
from vsgate.recording.reader import load_setpoints, read_plan_file, read_recording, write_plan_npz
from vsgate.recording.writer import RecordingStore, default_directory, default_keep
from vsgate.planner.samples import SampledTrajectory

_channels = itertools.count()
DELTA = np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5])


def out_and_back(q0: np.ndarray, period: float, delta=DELTA, duration: float = 0.4) -> SampledTrajectory:
    """Rest-to-rest quintic q0 -> q0 + delta -> q0 (each leg ``duration`` s): a loop that closes."""
    n = int(round(duration / period)) + 1
    s = np.linspace(0.0, 1.0, n)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    s = np.concatenate([s, s[::-1][1:]])
    return SampledTrajectory(q0 + np.outer(s, delta), period)


def record_execution(directory, traj: SampledTrajectory, profile, label: str = "test"):
    """Stream ``traj`` on simulated drives (standing at its first sample) and record it.
    Returns (recorder, result, latched targets per node)."""
    tb = Lockstep()
    side = DriveSession(profile, f"virtual:test-recording-{next(_channels)}", tb, sim_drives=True,
                     sim_initial=traj.q[0]).open()
    try:
        store = RecordingStore(directory, keep=DEFAULT_KEEP)
        rec = store.new(profile, n_samples=traj.n_samples, settle_cycles=side.loop.settle_cycles, label=label,
                        plan_summary={"duration": traj.duration})
        side.loop.recorder = rec
        handle = side.loop.submit(traj)
        side.loop.recorder = None
        result = handle.wait(60.0)
        rec.finish(result)
        # the loop holds the arm before and after the motion: what the drives latched during its SYNCs
        last = handle.first_sync + result.stats.cycles
        latched = {d.node_id: [e.counts for e in d.latch_log if handle.first_sync <= e.sync_count < last]
                   for d in side.arm}
    finally:
        side.close()
    return rec, result, latched


@pytest.fixture(scope="module")
def recorded(ur10, tmp_path_factory):
    directory = tmp_path_factory.mktemp("recordings")
    traj = out_and_back(ur10.home, ur10.servo_period)
    rec, result, latched = record_execution(directory, traj, ur10)
    assert result.completed
    return {"profile": ur10, "traj": traj, "log": rec.log_path, "sidecar": rec.sidecar_path, "latched": latched,
            "result": result}


def copy_recording(recorded, tmp_path, name="copy"):
    log = tmp_path / f"{name}.log"
    shutil.copy(recorded["log"], log)
    shutil.copy(recorded["sidecar"], log.with_suffix(".json"))
    return log


# --------------------------------------------------------------------------- what is recorded

def test_log_is_a_candump_log_python_can_reads_with_directions(recorded):
    msgs = list(can.LogReader(str(recorded["log"])))
    traj, prof = recorded["traj"], recorded["profile"]
    cycles = traj.n_samples + 5  # settle cycles of the streamer
    sent = [m for m in msgs if not m.is_rx]
    received = [m for m in msgs if m.is_rx]
    assert len(sent) == cycles * (prof.dof + 1)
    assert sum(m.arbitration_id == Sync.COB_ID for m in sent) == cycles
    # every drive answered every SYNC with TPDO1
    for d in prof.drives:
        assert sum(m.arbitration_id == tpdo1_cob_id(d.node_id) for m in received) == cycles
    first = sent[: prof.dof]
    assert [m.arbitration_id for m in first] == [rpdo1_cob_id(d.node_id) for d in prof.drives]
    cw, target = RPDO1_STRUCT.unpack(bytes(first[0].data))
    assert cw == 0x000F and target == int(prof.drives[0].to_counts(traj.q[0, 0]))
    text = recorded["log"].read_text().splitlines()
    assert text[0].startswith("(") and text[0].endswith((" T", " R"))


def test_sidecar_describes_the_execution(recorded):
    side = json.loads(recorded["sidecar"].read_text())
    prof = recorded["profile"]
    assert side["format"] == SIDECAR_FORMAT
    assert side["profile"] == "ur10" and side["servo_period"] == prof.servo_period
    assert side["node_ids"] == [1, 2, 3, 4, 5, 6] and side["joint_count"] == 6
    assert side["counts_mapping"][1] == {"node_id": 2, "counts_per_rev": prof.drives[1].counts_per_rev,
                                         "gear_ratio": prof.drives[1].gear_ratio, "direction": prof.drives[1].direction,
                                         "zero_offset": prof.drives[1].zero_offset}
    assert side["n_samples"] == recorded["traj"].n_samples and side["settle_cycles"] == 5
    assert side["plan_summary"] == {"duration": pytest.approx(recorded["traj"].duration)}
    assert side["start_time"].endswith("Z") and side["complete"] is True
    assert side["syncs_sent"] == recorded["traj"].n_samples + 5
    assert side["result"]["completed"] is True and len(side["log_sha256"]) == 64
    assert side["log_file"] == recorded["log"].name


def test_reading_back_gives_the_latched_targets_frame_for_frame(recorded):
    prof, traj = recorded["profile"], recorded["traj"]
    sp = read_recording(recorded["log"], prof)
    assert sp.kind == "recording" and sp.notes == []
    # every cycle's 0x607A == what each simulated drive latched at that SYNC
    for j, d in enumerate(prof.drives):
        assert sp.cycles.targets[:, j].tolist() == recorded["latched"][d.node_id]
    # counts -> rad through the DriveMapping: within half a count of the streamed trajectory
    assert sp.trajectory.q.shape == traj.q.shape
    half_count = np.array([0.5 / abs(d.counts_per_rad) for d in prof.drives])
    assert np.all(np.abs(sp.trajectory.q - traj.q) <= half_count * 1.0001)
    # feedback of every cycle decoded (no NaN) and equal to the actual positions the drives reported
    assert not np.isnan(sp.cycles.feedback).any()
    final = [float(d.to_rad(c)) for d, c in zip(prof.drives, sp.cycles.feedback[-1])]
    assert final == pytest.approx(list(recorded["result"].stats.final_positions), abs=1e-12)


def test_load_setpoints_accepts_the_sidecar_path_too(recorded):
    sp = load_setpoints(recorded["sidecar"], recorded["profile"])
    assert sp.trajectory.n_samples == recorded["traj"].n_samples


# --------------------------------------------------------------------------- bad recordings

def _lines(path):
    return path.read_text().splitlines(keepends=True)


def test_truncated_mid_line_is_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    raw = log.read_bytes()
    log.write_bytes(raw[: len(raw) // 2 + 7])
    with pytest.raises(RequestError, match=r"copy.log: line \d+: .*truncated"):
        read_recording(log, recorded["profile"])


def test_truncated_at_a_line_boundary_is_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    # cut right after an RPDO1 line: a cycle without its SYNC
    cut = next(i for i in range(len(lines) // 2, len(lines)) if " 201#" in lines[i])
    log.write_text("".join(lines[: cut + 1]))
    with pytest.raises(RequestError, match=r"RPDO1 to node\(s\) \[1\] after the last SYNC .*truncated"):
        read_recording(log, recorded["profile"])
    # cut right after a SYNC: structurally complete, but fewer cycles than the sidecar recorded
    cut = next(i for i in range(len(lines) // 2, len(lines)) if " 080#" in lines[i])
    log.write_text("".join(lines[: cut + 1]))
    with pytest.raises(RequestError, match=r"complete cycles in the log, the sidecar recorded \d+: .*truncated"):
        read_recording(log, recorded["profile"])


def test_garbage_line_is_refused_naming_the_line(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    lines.insert(40, "this is not a frame\n")
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match=r"copy.log: line 41: not a candump log line"):
        read_recording(log, recorded["profile"])


def test_frames_out_of_order_are_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    # a SYNC moved before the last RPDO1 of its cycle (timestamps kept in order, so only the order is wrong)
    k = next(i for i in range(100, len(lines)) if " 080#" in lines[i])
    j = max(i for i in range(k) if " 206#" in lines[i])
    ts_j, ts_k = lines[j].split(" ", 1), lines[k].split(" ", 1)
    lines[j], lines[k] = ts_j[0] + " " + ts_k[1], ts_k[0] + " " + ts_j[1]
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match=r"frames out of order: SYNC of cycle \d+ without an RPDO1 for node\(s\) \[6\]"):
        read_recording(log, recorded["profile"])


def test_a_duplicated_setpoint_is_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    k = next(i for i in range(50, len(lines)) if " 203#" in lines[i])
    lines.insert(k + 1, lines[k])
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match=r"line \d+: frames out of order: a second RPDO1 to node 3"):
        read_recording(log, recorded["profile"])


def test_timestamps_going_back_are_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    k = next(i for i in range(50, len(lines)) if lines[i].rstrip().endswith(" T"))
    ts, rest = lines[k].split(" ", 1)
    lines[k] = f"({float(ts[1:-1]) - 10.0:.6f}) {rest}"
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match=rf"line {k + 1}: frames out of order: sent frame stamped"):
        read_recording(log, recorded["profile"])


def test_modified_log_is_refused_by_checksum(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    k = next(i for i in range(50, len(lines)) if " 202#0F00" in lines[i])
    head, data = lines[k].split("#", 1)
    lines[k] = head + "#" + data[:6] + ("0" if data[6] != "0" else "1") + data[7:]  # one target digit changed
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match="SHA-256 of the log differs"):
        read_recording(log, recorded["profile"])


def test_missing_corrupt_or_unfinished_sidecar_is_refused(recorded, tmp_path):
    prof = recorded["profile"]
    log = copy_recording(recorded, tmp_path)
    side = log.with_suffix(".json")
    good = side.read_text()
    side.write_text(good[: len(good) // 2])
    with pytest.raises(RequestError, match="copy.json: sidecar is not valid JSON"):
        read_recording(log, prof)
    data = json.loads(good)
    del data["complete"]
    side.write_text(json.dumps(data))
    with pytest.raises(RequestError, match="never finished"):
        read_recording(log, prof)
    side.write_text(json.dumps({**json.loads(good), "format": "something-else"}))
    with pytest.raises(RequestError, match="not a vsgate recording sidecar"):
        read_recording(log, prof)
    side.unlink()
    with pytest.raises(RequestError, match="sidecar not found"):
        read_recording(log, prof)


def _other_profile(prof, **changes):
    return dataclasses.replace(prof, **changes)


def test_a_log_from_another_profile_is_refused(recorded):
    prof = recorded["profile"]
    five = _other_profile(prof, name="five-axis", joint_names=prof.joint_names[:5], drives=prof.drives[:5])
    with pytest.raises(RequestError, match="recorded with 6 joints .* but profile five-axis has 5"):
        read_recording(recorded["log"], five)
    shifted = tuple(dataclasses.replace(d, node_id=d.node_id + 10) for d in prof.drives)
    other_nodes = _other_profile(prof, name="other-nodes", drives=shifted)
    with pytest.raises(RequestError, match=r"node ids \[1, 2, 3, 4, 5, 6\] .* profile other-nodes has node ids "
                                           r"\[11, 12, 13, 14, 15, 16\]"):
        read_recording(recorded["log"], other_nodes)
    paper = load_profile("paper-arm")  # same node ids, other counts mapping
    with pytest.raises(RequestError, match=r"joint 0 \(joint_1\): recorded counts mapping .* differs"):
        read_recording(recorded["log"], paper)
    other_period = _other_profile(prof, servo_period=0.002)
    with pytest.raises(RequestError, match="servo period of 4 ms, profile ur10 streams at 2 ms"):
        read_recording(recorded["log"], other_period)
    renamed = _other_profile(prof, name="ur10-copy")
    sp = read_recording(recorded["log"], renamed)
    assert sp.notes and "recorded under profile 'ur10'" in sp.notes[0]


def test_rpdo_to_a_node_outside_the_profile_is_refused(recorded, tmp_path):
    log = copy_recording(recorded, tmp_path)
    lines = _lines(log)
    k = next(i for i in range(50, len(lines)) if " 203#" in lines[i])
    lines[k] = lines[k].replace(" 203#", " 207#")
    log.write_text("".join(lines))
    with pytest.raises(RequestError, match=r"RPDO1 to node 7, which is not a drive of profile ur10 .*another profile"):
        read_recording(log, recorded["profile"])


# --------------------------------------------------------------------------- decoding details

def _msg(cob, data=b"", rx=False, ts=0.0):
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False, is_rx=rx, timestamp=ts)


def test_feedback_logged_before_its_sync_is_assigned_to_that_sync(ur10):
    """The notifier thread may log a TPDO1 answer before the streamer logs its copy of the SYNC."""
    two = _other_profile(ur10, name="two", joint_names=ur10.joint_names[:2], drives=ur10.drives[:2])
    rp = lambda n, c: _msg(rpdo1_cob_id(n), RPDO1_STRUCT.pack(0x0F, c))  # noqa: E731
    tp = lambda n, c: _msg(tpdo1_cob_id(n), TPDO1_STRUCT.pack(0x27, c), rx=True)  # noqa: E731
    frames = [rp(1, 10), rp(2, 20), _msg(Sync.COB_ID), tp(1, 11), tp(2, 21),
              rp(1, 30), rp(2, 40), tp(1, 31), _msg(Sync.COB_ID), tp(2, 41)]
    cycles = decode_cycles(((None, m) for m in frames), two)
    assert cycles.targets.tolist() == [[10, 20], [30, 40]]
    assert cycles.feedback.tolist() == [[11, 21], [31, 41]]
    assert cycles.statuswords.tolist() == [[0x27, 0x27], [0x27, 0x27]]


def test_a_quick_stopped_recording_replays_only_the_setpoints_before_the_stop(recorded, ur10, tmp_path):
    two = _other_profile(ur10, name="two", joint_names=ur10.joint_names[:2], drives=ur10.drives[:2])
    cycles = decode_cycles(((None, m) for m in [
        _msg(rpdo1_cob_id(1), RPDO1_STRUCT.pack(0x0F, 5)), _msg(rpdo1_cob_id(2), RPDO1_STRUCT.pack(0x0F, 6)),
        _msg(Sync.COB_ID),
        _msg(rpdo1_cob_id(1), RPDO1_STRUCT.pack(0x02, 5)), _msg(rpdo1_cob_id(2), RPDO1_STRUCT.pack(0x02, 6)),
        _msg(Sync.COB_ID)]), two)
    assert cycles.controlwords.tolist() == [[0x0F, 0x0F], [0x02, 0x02]]


# --------------------------------------------------------------------------- store and retention

def test_retention_keeps_the_newest_n_and_leaves_other_files_alone(ur10, tmp_path):
    clock = itertools.count(1_765_000_000.0, 1.0)
    store = RecordingStore(tmp_path, keep=3, wall_clock=lambda: next(clock))
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "other.log").write_text("(0.0) can0 123#00\n")
    made = []
    for _ in range(5):
        rec = store.new(ur10, n_samples=1, settle_cycles=0, label="r")
        rec.finish()
        made.append(rec.sidecar_path)
    kept = store.recordings()
    assert kept == made[-3:]
    for side in made[:2]:
        assert not side.exists() and not side.with_suffix(".log").exists()
    for side in kept:
        assert side.with_suffix(".log").exists()
    assert (tmp_path / "notes.txt").exists() and (tmp_path / "other.log").exists()
    # a protected recording (the one being replayed) survives retention
    guarded = RecordingStore(tmp_path, keep=2, wall_clock=lambda: next(clock), protect=[kept[0].with_suffix(".log")])
    for _ in range(3):
        guarded.new(ur10, n_samples=1, settle_cycles=0).finish()
    assert kept[0].exists() and kept[0].with_suffix(".log").exists()
    assert len(guarded.recordings()) == 3  # the protected one + the newest 2


def test_default_directory_and_keep_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("VSGATE_RECORDINGS", raising=False)
    monkeypatch.delenv("VSGATE_RECORDINGS_KEEP", raising=False)
    monkeypatch.chdir(tmp_path)
    assert default_directory() == tmp_path / "recordings" and default_keep() == 20
    monkeypatch.setenv("VSGATE_RECORDINGS", str(tmp_path / "elsewhere"))
    monkeypatch.setenv("VSGATE_RECORDINGS_KEEP", "4")
    store = RecordingStore()
    assert store.directory == tmp_path / "elsewhere" and store.keep == 4
    monkeypatch.setenv("VSGATE_RECORDINGS_KEEP", "many")
    with pytest.raises(RequestError, match="VSGATE_RECORDINGS_KEEP: 'many' is not an integer"):
        RecordingStore()


def test_frames_after_finish_are_counted_not_silently_dropped(ur10, tmp_path):
    rec = RecordingStore(tmp_path, keep=2).new(ur10, n_samples=1, settle_cycles=0)
    rec(_msg(Sync.COB_ID, ts=1.0))
    side = rec.finish()
    assert side["frames_sent"] == 1 and side["syncs_sent"] == 1 and side["write_errors"] == 0
    rec(_msg(Sync.COB_ID, ts=2.0))
    assert rec.write_errors == 1


# --------------------------------------------------------------------------- plan files

def test_plan_files_of_vsgate_plan_out_are_read(ur10, tmp_path):
    """Both files ``vsgate plan --out`` writes (vsgate.planner.trajectory_io), from a real plan."""
    import vsgate
    from vsgate.planner.trajectory_io import write_samples

    goal = ur10.home + np.array([0.4, -0.3, 0.2, 0.1, -0.2, 0.3])
    plan = vsgate.plan({"profile": "ur10", "grid": 200,
                        "path": {"kind": "joint", "waypoints": [ur10.home.tolist(), goal.tolist()]}})
    npz, csv = write_samples(plan.samples, tmp_path / "plan", "ur10", ur10.joint_names)
    for f in (npz, csv):
        sp = load_setpoints(f, ur10)
        assert sp.kind == "plan" and sp.notes == []
        assert np.allclose(sp.trajectory.q, plan.samples.q, rtol=0, atol=1e-10)
    sp = read_plan_file(npz, dataclasses.replace(ur10, name="ur10-copy"))
    assert sp.notes == ["planned for profile 'ur10'; checked against ur10-copy's limits"]


def test_bad_plan_files_are_refused(ur10, tmp_path):
    traj = out_and_back(ur10.home, ur10.servo_period)
    with pytest.raises(RequestError, match="sampled every 2 ms, profile ur10 streams at 4 ms"):
        read_plan_file(write_plan_npz(tmp_path / "fast.npz", traj.q, 0.002), ur10)
    with pytest.raises(RequestError, match=r"q has shape \(201, 5\), profile ur10 needs \(n, 6\)"):
        read_plan_file(write_plan_npz(tmp_path / "five.npz", traj.q[:, :5], traj.period), ur10)
    bad = tmp_path / "broken.npz"
    bad.write_bytes(write_plan_npz(tmp_path / "ok.npz", traj.q, traj.period).read_bytes()[:300])
    with pytest.raises(RequestError, match="broken.npz: cannot read trajectory"):
        read_plan_file(bad, ur10)
    q = traj.q.copy()
    q[7, 2] = np.nan
    with pytest.raises(RequestError, match="non-finite"):
        read_plan_file(write_plan_npz(tmp_path / "nan.npz", q, traj.period), ur10)
    csv = tmp_path / "ok.csv"
    lines = csv.read_text().splitlines(keepends=True)
    short = tmp_path / "short.csv"
    short.write_text("".join(lines[:30]) + lines[30][: len(lines[30]) // 2] + "\n")
    with pytest.raises(RequestError, match="short.csv: cannot read trajectory"):
        read_plan_file(short, ur10)
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(RequestError, match=r"unknown file type '\.txt'"):
        load_setpoints(tmp_path / "x.txt", ur10)
