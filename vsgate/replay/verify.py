"""``--verify``: the drive feedback of a replay compared with the recording's and with the setpoints.

The feedback is the TPDO1 position actual (0x6064) answering each SYNC, decoded from the frames of each
run like a recording (:func:`vsgate.recording.decode.decode_cycles`); the recording's feedback is compared
cycle by cycle for recordings replayed at rate 1 (the same setpoints), the setpoints always.
"""
from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

from vsgate.planner.samples import SampledTrajectory
from vsgate.recording.decode import decode_cycles
from vsgate.replay.prepare import ReplayPlan


@dataclass
class Verification:
    """Peak deviations per joint (rad): feedback vs the recording's feedback, feedback vs setpoints."""

    vs_recording: np.ndarray | None = None
    vs_setpoints: np.ndarray | None = None
    cycles_compared: int = 0


def verify_run(frames: list[can.Message], plan: ReplayPlan, run_traj: SampledTrajectory, is_main: bool,
               acc: Verification) -> None:
    """Fold one run's feedback into ``acc`` (see :class:`Verification`)."""
    prof = plan.profile
    cycles = decode_cycles(((None, m) for m in frames), prof, "replay")
    n = min(run_traj.n_samples, cycles.n_cycles)
    scale = np.array([abs(d.counts_per_rad) for d in prof.drives])
    fb = cycles.feedback[:n]
    dev_sp = np.nanmax(np.abs(fb - cycles.targets[:n]), axis=0, initial=0.0) / scale
    acc.vs_setpoints = dev_sp if acc.vs_setpoints is None else np.maximum(acc.vs_setpoints, dev_sp)
    ref = plan.setpoints.recorded_feedback
    if is_main and ref is not None and plan.rate == 1.0:
        ref = ref[plan.first_sample: plan.first_sample + n]
        m = min(len(ref), n)
        d = np.abs(fb[:m] - ref[:m])
        dev_rec = np.nanmax(np.where(np.isnan(d), -np.inf, d), axis=0, initial=0.0) / scale
        acc.vs_recording = dev_rec if acc.vs_recording is None else np.maximum(acc.vs_recording, dev_rec)
        acc.cycles_compared += m
