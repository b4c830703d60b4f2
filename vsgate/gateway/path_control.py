"""Stop along the path, live speed override and resume, for the gateway's executions.

An execution is one or two **legs** laid end to end in the samples the servo loop streams (an approach move,
then the plan), each the servo samples of one plan. Right after an execution starts, a background thread
has the re-timing process (:mod:`vsgate.gateway.retime_worker`) load each leg: it plans the leg's request
again (planning is deterministic; a digest of the samples is compared with the ones streaming) and keeps
its :class:`vsgate.planner.retime.Retimer`, which then answers with re-timed samples. With it:

- **path stop** (:meth:`PathControl.path_stop`): from the state (s, ṡ) of a sample the loop has not sent
  yet, the rest of the leg decelerates along the path at the minimum admissible s̈ and comes to rest on it
  (the later legs are dropped); it is spliced into the running motion (:meth:`ServoLoop.splice`), which
  then ends at rest with the drives enabled and holding. The first try starts from the sample the loop
  sends next; a try that comes too late (the computation outlasted the cycle) starts further ahead.
  Without re-timing data (a jerk-limited plan, data not fetched yet after ``data_timeout`` s) the stop is a
  quick stop, and the reply says so.
- **override** (:meth:`PathControl.override`): the rest of the motion re-timed to f × its time-optimal
  speed with a transition inside the limits; later legs run at f too; 0 is a path stop.
- **resume** (:meth:`PathControl.resume`): after a path stop, the rest of the leg is planned again from
  rest (velocity sinking on the leg's rows from the stop on) and the later legs follow, at the factor in
  force; a quick stop or a fault leaves nothing to resume (the arm may have left the path).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vsgate.errors import RequestError, SafetyError, VsgateError
from vsgate.gateway.retime_worker import LocalRetimers, RetimeWorker, q_digest
from vsgate.gateway.store import new_id
from vsgate.planner.retime import check_factor
from vsgate.planner.samples import SampledTrajectory

log = logging.getLogger(__name__)

#: planned samples ahead whose stops along the path are kept at hand while a motion runs
STANDBY = 8
#: s an override waits for a leg's re-timing data (a stop queued behind it waits that long at most)
OVERRIDE_WAIT = 0.5


@dataclass
class Leg:
    """One plan's samples inside an execution; ``first`` is the index of its sample 0 there."""

    request: dict
    samples: SampledTrajectory
    first: int = 0
    length: int = 0
    #: the key of its Retimer in the re-timing process (None until loaded, or when it cannot be re-timed)
    key: str | None = None
    error: str | None = None
    ready: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self):
        self.length = self.length or self.samples.n_samples

    @property
    def planned_factor(self) -> float:
        """The plan-time override its samples were planned at."""
        return float(self.request.get("override", 1.0))

    @property
    def last(self) -> int:
        return self.first + self.length - 1


@dataclass
class Resumable:
    """Where a path stop left an execution: leg ``leg`` at rest at path coordinate ``s``."""

    execution_id: str
    legs: list[Leg]
    leg: int
    s: float
    factor: float


@dataclass
class Tracked:
    execution_id: str
    legs: list[Leg]
    factor: float = 1.0
    path_stop: dict | None = None
    #: the samples streaming are still the planned ones (no re-timed rest spliced in yet)
    nominal: bool = True
    #: a stop along the path has been spliced in: the motion only comes to rest now
    stopping: bool = False
    #: stops along the path from the next planned samples, by sample index, ready before they are asked for
    standby: dict[int, SampledTrajectory] = field(default_factory=dict)


class PathControl:
    """Path stop, override and resume over ``motion`` (a :class:`vsgate.gateway.loop_motion.LoopMotion`); the
    Retimers in one spawned process (``processes`` 1, on ``cpus``, None: as inherited) or in this one (0: tests,
    debugging)."""

    def __init__(self, profile, motion, *, processes: int = 1, data_timeout: float = 2.0, stop_timeout: float = 10.0,
                 cpus: frozenset[int] | None = None):
        self.profile = profile
        self.retimers = RetimeWorker(cpus=cpus) if processes else LocalRetimers()
        self._closed = threading.Event()
        self.motion = motion
        self.data_timeout = data_timeout
        self.stop_timeout = stop_timeout
        self.period = profile.servo_period
        self._lock = threading.RLock()
        self._tracked: Tracked | None = None
        self._resumable: Resumable | None = None
        #: seconds a re-timing and its hand-over took (moving estimate, for where to start the next one)
        self.estimate = 0.002

    # ------------------------------------------------------------------ execution lifecycle
    def begin(self, execution_id: str, legs: list[Leg], factor: float = 1.0) -> None:
        """A new execution streams ``legs``: fetch their re-timing data in the background."""
        first = 0
        for leg in legs:
            leg.first, first = first, first + leg.length
        tracked = Tracked(execution_id, legs, factor)
        with self._lock:
            self._tracked = tracked
            self._resumable = None
        threading.Thread(target=self._fetch, args=(legs,), name="vsgate-retime-fetch", daemon=True).start()
        threading.Thread(target=self._keep_standby, args=(tracked,), name="vsgate-stop-standby", daemon=True).start()

    def _keep_standby(self, tracked: Tracked) -> None:
        """While the planned samples stream, keep the stops from the next ``STANDBY`` samples at hand (the
        re-timing process has them precomputed), so that a path stop needs no computation and no round trip
        before it is handed over; refreshed every ``STANDBY`` / 2 cycles."""
        while self._tracked is tracked and tracked.nominal and not self._closed.is_set():
            run = self.motion.loop.motion
            if run is None or self.motion.execution_id != tracked.execution_id:
                if self.motion.execution_id != tracked.execution_id:
                    return
                time.sleep(self.period)
                continue
            try:
                self._fill_standby(tracked, run)
            except Exception as exc:  # noqa: BLE001 - the stop is then computed on request
                log.debug("standby stops: %s", exc)
            time.sleep(STANDBY / 2 * self.period)

    def _fill_standby(self, tracked: Tracked, run) -> None:
        prepared = run.prepared  # once: a splice may replace it meanwhile
        k, traj = run.sample, prepared.trajectory
        for idx in [i for i in list(tracked.standby) if i < k]:  # list(): one step, the stop thread reads it
            tracked.standby.pop(idx, None)
        for idx in range(max(k, 0), min(k + STANDBY, prepared.n_samples)):
            leg = tracked.legs[_leg_at(tracked.legs, idx)]
            if idx in tracked.standby or not leg.ready.is_set() or leg.key is None or not tracked.nominal:
                continue
            tracked.standby[idx] = self.retimers.retime(leg.key, float(traj.s[idx]), float(traj.sd[idx]), 0.0)

    def _fetch(self, legs: list[Leg]) -> None:
        for leg in legs:
            if leg.ready.is_set():
                continue
            if self._closed.is_set():
                leg.error = "the gateway is closing"
                leg.ready.set()
                continue
            key = new_id("leg")
            try:
                digest = self.retimers.load(key, leg.request)
                if digest != q_digest(leg.samples.q):
                    leg.error = "the re-planned motion differs from the one streaming: no re-timing"
                    self.retimers.drop(key)
                else:
                    leg.key = key
            except Exception as exc:  # noqa: BLE001 - a path stop then falls back to a quick stop and says why
                log.warning("re-timing data for a leg unavailable: %s", exc)
                leg.error = f"re-timing data unavailable: {exc}"
            finally:
                leg.ready.set()

    def close(self) -> None:
        self._closed.set()
        self.retimers.close()

    def on_event(self, event: dict) -> None:
        """Gateway events: an execution that ends in a fault or a quick stop leaves nothing to resume."""
        kind = event.get("event")
        if kind in ("fault", "result") or (kind == "stopped" and event.get("mode") != "path"):
            with self._lock:
                self._resumable = None

    @property
    def resumable(self) -> Resumable | None:
        return self._resumable

    def status(self) -> dict:
        """For the gateway's state: the override of the running execution, and what a resume would continue."""
        with self._lock:
            tracked, point = self._tracked, self._resumable
        running = tracked is not None and tracked.execution_id == self.motion.execution_id
        return {"override": tracked.factor if running else None,
                "resumable": None if point is None else {"execution_id": point.execution_id, "s": point.s,
                                                         "leg": point.leg, "factor": point.factor}}

    # ------------------------------------------------------------------ stop along the path
    def path_stop(self) -> dict:
        """Decelerate the running motion along its path to rest; returns once it is at rest (or a quick
        stop when it cannot be re-timed). Idle: a no-op that says whether a path stop holds the arm."""
        tracked, run = self._current()
        if run is None:
            with self._lock:
                resumable = self._resumable
            if resumable is not None:
                return {"stopped": True, "mode": "path", "was_running": False, "resumable": True,
                        "message": f"already stopped on the path (execution {resumable.execution_id}); "
                                   "resume to continue"}
            return {"stopped": True, "mode": "path", "was_running": False, "message": "nothing is moving"}
        try:
            info = self._retime_running(tracked, run, 0.0)
        except _AtEnd:
            result = run.wait(self.stop_timeout)
            return {"stopped": result is not None, "mode": "path", "was_running": True,
                    "execution_id": tracked.execution_id, "resumable": False, "message": "the motion was at its end",
                    **({} if result is None or result.completed else {"fault": result.cause.message})}
        except Exception as exc:  # noqa: BLE001 - whatever failed, the arm stops: the quick way
            if not isinstance(exc, _NoRetiming):
                log.exception("path stop failed; quick stop instead")
            ok = self.motion.stop(self.stop_timeout)
            return {"stopped": ok, "mode": "quick", "was_running": True, "execution_id": tracked.execution_id,
                    "message": f"quick stop instead of a path stop: {exc}"}
        tracked.path_stop = info
        result = run.wait(self.stop_timeout)
        if result is None:
            raise VsgateError(f"the path stop did not come to rest within {self.stop_timeout:g} s")
        leg = tracked.legs[info["leg"]]
        at_end = info["leg"] == len(tracked.legs) - 1 and info["s_stop"] >= float(leg.samples.s[-1])
        resumable = result.completed and not at_end
        with self._lock:
            if resumable and self._tracked is tracked:  # not if another execution began meanwhile
                self._resumable = Resumable(tracked.execution_id, tracked.legs, info["leg"], info["s_stop"],
                                            tracked.factor)
        extra = {} if result.completed else {"message": f"the stop was cut short: {result.cause.message}"}
        return {"stopped": result.completed, "mode": "path", "was_running": True,
                "execution_id": tracked.execution_id, "resumable": resumable, **info, **extra}

    def _current(self, wait: float = 2.0):
        """(tracked execution, its running MotionRun), or (…, None) when nothing moves. An execution that is
        starting (handed to the drive side, not yet tracked here or not yet taken by the loop) is waited for,
        so a stop in that moment is not lost."""
        deadline = time.monotonic() + wait
        while True:
            with self._lock:
                tracked = self._tracked
            exec_id = self.motion.execution_id
            run = self.motion.loop.motion
            if exec_id is None:
                return tracked, None
            if tracked is not None and tracked.execution_id == exec_id and run is not None \
                    and run is self.motion.run:
                return tracked, run
            if time.monotonic() > deadline:
                return tracked, None
            time.sleep(0.0005)

    def forget(self) -> None:
        """A quick stop: the arm may have left the path, nothing to resume."""
        with self._lock:
            self._resumable = None

    # ------------------------------------------------------------------ override
    def override(self, factor) -> dict:
        """Re-time the running motion to ``factor`` × its time-optimal speed (0: a path stop)."""
        f = check_factor(factor)
        if f == 0.0:
            return {"factor": 0.0, **self.path_stop()}
        tracked, run = self._current()
        if run is not None and tracked.stopping:
            raise SafetyError("override refused: a stop along the path is under way (resume afterwards)")
        if run is None:
            raise SafetyError("override: no motion is running (the factor applies to a running motion; "
                              "give \"override\" in the plan request for a plan-time default)")
        try:
            info = self._retime_running(tracked, run, f)
        except _NoRetiming as exc:
            raise SafetyError(f"override refused: {exc}") from None
        tracked.factor = f
        return {"factor": f, "execution_id": tracked.execution_id, **info}

    # ------------------------------------------------------------------ resume
    def resume_samples(self) -> tuple[Resumable, SampledTrajectory, list[Leg]]:
        """The rest of the path-stopped execution from rest, and its legs; RequestError if nothing to resume."""
        with self._lock:
            point = self._resumable
        if point is None:
            raise RequestError("resume: nothing to resume (no execution was stopped along its path since the last "
                               "execution, quick stop or fault)")
        leg = point.legs[point.leg]
        parts, legs = [], []
        if point.s < float(leg.samples.s[-1]):  # a stop at the very end of a leg resumes with the next one
            rest = self.retimers.resume(leg.key, point.s, point.factor)
            parts.append(rest)
            legs.append(Leg(leg.request, leg.samples, length=rest.n_samples, key=leg.key))
        for lg in point.legs[point.leg + 1:]:
            self._wait_ready(lg, point.factor)
            samples = self._from_rest(lg, point.factor)
            parts.append(samples)
            legs.append(Leg(lg.request, lg.samples, length=samples.n_samples, key=lg.key, error=lg.error))
        if not parts:
            raise RequestError("resume: nothing to resume (the motion was stopped at its end)")
        for lg in legs:
            lg.ready.set()
        return point, _join(parts), legs

    # ------------------------------------------------------------------ the splice
    def _retime_running(self, tracked: Tracked, run, factor: float) -> dict:
        """Splice the re-timed rest (``factor``; 0: stop) into ``run``; tries from later samples when late."""
        requested = run.sample
        extra = 0
        for attempt in range(8):
            now = run.sample
            ahead = self._ahead() + extra
            # a stop kept at hand from a sample not sent yet beats computing one from as far ahead
            kept = [i for i in list(tracked.standby) if now <= i <= now + ahead] \
                if factor == 0.0 and tracked.nominal else []
            ready = bool(kept)
            after = min(max(min(kept) if ready else now + ahead, now, 0), run.prepared.n_samples - 1)
            index = _leg_at(tracked.legs, after)
            leg = tracked.legs[index]
            traj = run.prepared.trajectory
            if factor == 0.0 and index == len(tracked.legs) - 1 and traj.sd[after] == 0.0 \
                    and traj.s[after] >= leg.samples.s[-1]:
                raise _AtEnd()
            self._wait_ready(leg, factor)
            later = tracked.legs[index + 1:] if factor > 0 else []
            for lg in later:
                self._wait_ready(lg, factor)
            t0 = time.perf_counter()
            traj = run.prepared.trajectory
            tail = tracked.standby.get(after) if factor == 0.0 and tracked.nominal else None
            if tail is None:
                tail = self.retimers.retime(leg.key, float(traj.s[after]), float(traj.sd[after]), factor)
            parts = [tail] + [self._from_rest(lg, factor) for lg in later]
            joined = _join(parts)
            if factor == 0.0:
                self.motion.mark_path_stop(tracked.execution_id, float(tail.s[-1]))
            try:
                req = self.motion.loop.splice(run, after, joined, wait=False)
            except BaseException:
                if factor == 0.0:
                    self.motion.mark_path_stop(tracked.execution_id, None)
                raise
            spent = time.perf_counter() - t0  # re-timing and hand-over; the loop takes it at its next cycle
            if not ready:
                self.estimate = 0.7 * self.estimate + 0.3 * spent
            self.motion.loop.await_splice(run, req, 2.0)
            if not req.accepted and factor == 0.0:
                self.motion.mark_path_stop(tracked.execution_id, None)
            if req.accepted:
                tracked.nominal = False
                tracked.stopping = tracked.stopping or factor == 0.0
                tracked.standby.clear()
                leg.length = after - leg.first + 1 + tail.n_samples
                first = leg.last + 1
                for lg, part in zip(later, parts[1:]):
                    lg.first, lg.length, first = first, part.n_samples, first + part.n_samples
                for lg in tracked.legs[index + 1 + len(later):]:  # a stop: they wait for a resume, not streamed
                    lg.first, lg.length = first, 0
                # cycles from the request to the first re-timed sample (1: the very next cycle)
                return {"leg": index, "from_sample": after, "start_cycle": after - requested + 1,
                        "compute_ms": spent * 1e3,
                        "attempts": attempt + 1, "s_start": float(traj.s[after]),
                        "s_stop": float(tail.s[-1]), "duration_left": joined.duration}
            if run.done or "already sent" not in req.reason:
                raise _NoRetiming(f"the motion could not be re-timed: {req.reason}")
            extra += 1
        raise _NoRetiming("the re-timed motion was late for the servo loop 8 times")

    def _ahead(self) -> int:
        """Samples after the last one sent to start from: 0 (the next cycle's) when the re-timing should be
        handed over before that cycle begins, else as many cycles as it is expected to take."""
        loop = self.motion.loop
        room = loop.next_cycle_at - loop.clock()
        need = 1.25 * self.estimate
        if room > need:
            return 0
        return max(1, math.ceil((need - room) / self.period))

    def _wait_ready(self, leg: Leg, factor: float) -> None:
        """A stop waits up to ``data_timeout`` for the leg's data; an override at most ``OVERRIDE_WAIT`` (it shares
        the stop lane: a stop behind it must not wait long)."""
        wait = self.data_timeout if factor == 0.0 else min(OVERRIDE_WAIT, self.data_timeout)
        if not leg.ready.wait(wait):
            raise _NoRetiming(f"re-timing data not ready after {wait:g} s; try again")
        if leg.key is None:
            raise _NoRetiming(leg.error or "no re-timing data")

    def _from_rest(self, leg: Leg, factor: float) -> SampledTrajectory:
        """A whole leg from rest at ``factor`` (its own samples at the factor it was planned at)."""
        if abs(factor - leg.planned_factor) < 1e-12 or leg.key is None:
            return leg.samples
        return self.retimers.from_rest(leg.key, factor)


class _NoRetiming(VsgateError):
    pass


class _AtEnd(Exception):
    """A path stop asked when the motion is already at rest at its end."""


def _leg_at(legs: list[Leg], sample: int) -> int:
    for i, leg in enumerate(legs):
        if leg.first <= sample <= leg.last:
            return i
    return len(legs) - 1


def _join(parts: list[SampledTrajectory]) -> SampledTrajectory:
    """Samples one after the other (each part's first sample one period after the previous part's last)."""
    if len(parts) == 1:
        return parts[0]
    out = {}
    for name in ("q", "qd", "qdd", "tau", "s", "sd", "sdd"):
        arrays = [getattr(p, name) for p in parts]
        out[name] = None if any(a is None for a in arrays) else np.concatenate(arrays, axis=0)
    return SampledTrajectory(period=parts[0].period, **out)
