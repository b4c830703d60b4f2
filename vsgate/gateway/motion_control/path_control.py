"""Stop along the path, live speed override and resume, for the gateway's executions.

An execution is one or two **legs** laid end to end in the samples the servo loop streams (an approach move,
then the plan), each the servo samples of one plan. Before an execution is handed to the loop
(:meth:`PathControl.stage`), the re-timing process (:mod:`vsgate.gateway.motion_control.retime_worker`) loads each leg (it
plans the leg's request again: planning is deterministic, and a digest of the samples is compared with the
ones about to stream) and the execution's :class:`vsgate.gateway.motion_control.stop_table.StopTable` gets the stops from
its first samples; from then on the table's feeder keeps the stops from every sample up to 0.6 s ahead of the
loop ready in this process. With it:

- **path stop** (:meth:`PathControl.request_stop`, :meth:`PathControl.path_stop`): asked for in the Zenoh
  callback itself (a few microseconds: a request left for the loop), taken by the loop thread at the start of
  the next cycle, which splices in the stop from the sample it sent last out of the table (the first re-timed
  setpoint goes out in that very cycle: the reply's ``start_cycle`` 1), or, when that stop is not at hand
  (the re-timing data not loaded, the table not filled that far after an override), quick-stops in that same
  cycle; never a wait. The later legs are dropped; the motion ends at rest on the path, drives enabled.
- **override** (:meth:`PathControl.override`): a short first splice taken by the loop thread from the stop
  table at the start of the next cycle (a slower one: the stop from the sample sent last; a faster one: the
  speed-up part of the highest factor ≤ f kept for one of the next 3 samples), else computed on request (the
  rest at f × the time-optimal speed for 0.5 s, then a stop along the path); then the whole rest re-timed
  behind it, spliced from a sample of the first part (later legs run at f too); 0 is a path stop.
- **resume** (:meth:`PathControl.resume_samples`): after a path stop, the rest of the leg is planned again from
  rest (velocity sinking on the leg's rows from the stop on) and the later legs follow, at the factor in
  force; a quick stop or a fault leaves nothing to resume (the arm may have left the path).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from vsgate.errors import RequestError, SafetyError, VsgateError
from vsgate.gateway.motion_control.path_override import NoRetiming, OverrideSplicer, join_samples, leg_at  # noqa: F401
from vsgate.gateway.motion_control.retime_worker import LocalRetimers, RetimeWorker, q_digest
from vsgate.gateway.motion_control.stop_table import Entry, StopTable, join
from vsgate.gateway.store import new_id
from vsgate.planner.retiming.retime import check_factor
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.motion_run import SpliceRequest

log = logging.getLogger(__name__)

#: s an execution waits before it is handed to the loop for its legs' re-timing data and its first stops
STAGE_WAIT = 10.0
#: s a path stop's request may wait for the loop's answer (it answers at its next cycle)
ANSWER_WAIT = 2.0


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
    table: StopTable | None = None
    #: the run of the execution before this one (this one's run is the next LoopMotion.run), and this one's
    previous_run: object | None = None
    run: object | None = None
    path_stop: dict | None = None
    #: a stop along the path has been asked for: only the stop may be spliced now
    stopping: bool = False
    stop_req: SpliceRequest | None = None
    #: the sample the loop had sent when the stop was asked for, and the loop's verdict (True: spliced)
    requested: int = -1
    verdict: bool | None = None
    picked: Entry | None = None
    t_request: float = 0.0
    t_pick: float = 0.0
    #: (the run's samples, the Entry) of an override's first part taken from the stop table: while those samples
    #: run, the motion is on that stop already, and a path stop keeps it
    override_stop: tuple | None = None


class PathControl:
    """Path stop, override and resume over ``motion`` (a :class:`vsgate.gateway.motion_control.loop_motion.LoopMotion`); the
    Retimers in one spawned process (``processes`` 1, on ``cpus``, None: as inherited) or in this one (0: tests,
    debugging)."""

    def __init__(self, profile, motion, *, processes: int = 1, data_timeout: float = 2.0, stop_timeout: float = 10.0,
                 cpus: frozenset[int] | None = None):
        self.profile = profile
        self.retimers = RetimeWorker(cpus=cpus, profile=getattr(profile, "name", None)) if processes \
            else LocalRetimers()
        self._closed = threading.Event()
        self.motion = motion
        self.data_timeout = data_timeout
        self.stop_timeout = stop_timeout
        self.period = profile.servo_period
        self._lock = threading.RLock()
        self._tracked: Tracked | None = None
        self._staged: Tracked | None = None
        self._resumable: Resumable | None = None
        self.overrides = OverrideSplicer(self)

    # ------------------------------------------------------------------ execution lifecycle
    def stage(self, execution_id: str, legs: list[Leg], factor: float, samples: SampledTrajectory,
              wait: float = STAGE_WAIT) -> bool:
        """Before ``samples`` (the legs end to end) go to the loop: load the legs' re-timing data and the stops
        from the first samples, waiting up to ``wait`` s; True if the first stops are at hand."""
        first = 0
        for leg in legs:
            leg.first, first = first, first + leg.length
        tracked = Tracked(execution_id, legs, factor, previous_run=self.motion.run)
        tracked.table = StopTable(self.profile, legs, self.retimers, lambda: self._run_of(tracked),
                                  paused=self.overrides.busy.is_set, factor=lambda: tracked.factor,
                                  ups_paused=self.overrides.active.is_set)
        tracked.table.set_nominal(samples)
        with self._lock:
            self._staged = tracked
        self._fetch_in_background(legs)
        try:
            return tracked.table.fill_first(wait)
        except Exception as exc:  # noqa: BLE001 - the feeder tries again once the motion runs
            log.warning("first stops of execution %s: %s", execution_id, exc)
            return False

    def begin(self, execution_id: str, legs: list[Leg], factor: float = 1.0) -> None:
        """A new execution streams ``legs`` (staged before, or staged now: then its first samples may have no
        stop at hand yet); its stop table is kept filled from now on."""
        with self._lock:
            staged, self._staged = self._staged, None
        if staged is None or staged.execution_id != execution_id:
            samples = _join([leg.samples.window(0, leg.length) for leg in legs])
            started = self.motion.execution_id == execution_id  # the run streaming may be this one's already
            staged = Tracked(execution_id, legs, factor, previous_run=None if started else self.motion.run)
            first = 0
            for leg in legs:
                leg.first, first = first, first + leg.length
            staged.table = StopTable(self.profile, legs, self.retimers, lambda: self._run_of(staged),
                                    paused=self.overrides.busy.is_set, factor=lambda: staged.factor,
                                    ups_paused=self.overrides.active.is_set)
            staged.table.set_nominal(samples)
            self._fetch_in_background(legs)
        staged.factor = factor
        with self._lock:
            old, self._tracked = self._tracked, staged
            self._resumable = None
        if old is not None and old.table is not None:
            old.table.close()
        staged.table.start()

    def _run_of(self, tracked: Tracked):
        """The execution's MotionRun once it is handed to the loop (None before)."""
        if tracked.run is None:
            run = self.motion.run
            if run is not None and run is not tracked.previous_run and self.motion.execution_id == tracked.execution_id:
                tracked.run = run
        return tracked.run

    def _fetch_in_background(self, legs: list[Leg]) -> None:
        threading.Thread(target=self._fetch, args=(legs,), name="vsgate-retime-fetch", daemon=True).start()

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
        with self._lock:
            tracked = self._tracked
        if tracked is not None and tracked.table is not None:
            tracked.table.close()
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

    def forget(self) -> None:
        """A quick stop: the arm may have left the path, nothing to resume."""
        with self._lock:
            self._resumable = None

    # ------------------------------------------------------------------ stop along the path
    def request_stop(self) -> bool:
        """Ask the loop for a path stop at its next cycle (non-blocking: the Zenoh callback calls it). True if
        the request is with the loop (or one was already); False when no execution of ours is running."""
        with self._lock:
            tracked = self._tracked
        if tracked is None:
            return False
        if tracked.stop_req is not None:
            return True
        run = self._run_of(tracked)
        if run is None or run.done:
            return False
        req = SpliceRequest(-1, None)
        req.pick = lambda r: self._pick(tracked, req, r)
        loop = self.motion.loop
        with loop._cond:  # the loop takes requests under it: the one slot is replaced atomically
            if run.done or tracked.stop_req is not None:
                return tracked.stop_req is not None
            old = run.splice_request
            if old is not None:  # an override's part: the stop comes first
                old.reason = "a stop along the path came first"
                old.done.set()
            tracked.stopping, tracked.stop_req = True, req
            tracked.requested, tracked.t_request = run.sample, time.perf_counter()
            run.splice_request = req
        return True

    def _pick(self, tracked: Tracked, req: SpliceRequest, run) -> bool | None:
        """The loop thread, at the start of a cycle: the stop from the sample sent last, from the table."""
        tracked.t_pick = time.perf_counter()
        if run.last_sample_sent:
            req.reason = "the motion was at its end"
            tracked.verdict = None
            return None
        entry, why = tracked.table.lookup(run)
        if entry is None and tracked.override_stop is not None and tracked.override_stop[0] is run.prepared:
            entry = on_stop(run, tracked.override_stop[1])  # an override's first part: on that stop already
            req.after, req.prepared = entry.after, run.prepared
            tracked.picked, tracked.verdict = entry, True
            self.motion.mark_path_stop(tracked.execution_id, entry.s_stop)
            return True
        if entry is None:
            req.reason = f"quick stop instead of a path stop: {why}"
            tracked.verdict = False
            return False
        req.after, req.prepared = entry.after, join(run.prepared, entry)
        tracked.picked, tracked.verdict = entry, True
        self.motion.mark_path_stop(tracked.execution_id, entry.s_stop)
        return True

    def path_stop(self) -> dict:
        """Decelerate the running motion along its path to rest; returns once it is at rest (or quick-stopped
        when no stop along the path was at hand). Idle: a no-op that says whether a path stop holds the arm."""
        tracked, run = self._current()
        if run is None:
            with self._lock:
                resumable = self._resumable
            if resumable is not None:
                return {"stopped": True, "mode": "path", "was_running": False, "resumable": True,
                        "message": f"already stopped on the path (execution {resumable.execution_id}); "
                                   "resume to continue"}
            return {"stopped": True, "mode": "path", "was_running": False, "message": "nothing is moving"}
        base = {"was_running": True, "execution_id": tracked.execution_id}
        if not self.request_stop():
            if run.done or run.last_sample_sent:
                return self._at_end(run, base)
            ok = self.motion.stop(self.stop_timeout)
            return {"stopped": ok, "mode": "quick", **base, "message": "quick stop instead of a path stop: the "
                    "motion could not be handed a stop along the path"}
        req = tracked.stop_req
        if not req.done.wait(ANSWER_WAIT):
            self.motion.loop.await_splice(run, req, 0.0)  # withdrawn: the loop never takes it now
        if req.accepted:
            return self._settle(tracked, run, base)
        if tracked.verdict is None and "at its end" in req.reason:
            return self._at_end(run, base)
        ok = self.motion.stop(self.stop_timeout)  # the loop quick-stopped already (or does now): wait for it
        return {"stopped": ok, "mode": "quick", **base,
                "message": req.reason or "quick stop instead of a path stop: the servo loop did not take it"}

    def _at_end(self, run, base: dict) -> dict:
        with self._lock:
            tracked = self._tracked
        if tracked is not None:
            self.motion.mark_path_stop(tracked.execution_id, None)
        result = run.wait(self.stop_timeout)
        return {"stopped": result is not None, "mode": "path", **base, "resumable": False,
                "message": "the motion was at its end",
                **({} if result is None or result.completed else {"fault": result.cause.message})}

    def _settle(self, tracked: Tracked, run, base: dict) -> dict:
        """The stop is spliced in: the legs as they now are (for a resume), then wait for rest."""
        entry = tracked.picked
        legs = tracked.legs
        leg = legs[entry.leg]
        leg.length = entry.after - leg.first + 1 + entry.counts.shape[0]
        for lg in legs[entry.leg + 1:]:  # dropped: they wait for a resume
            lg.first, lg.length = leg.last + 1, 0
        traj = run.prepared.trajectory  # the samples up to the stop's start are the ones that went out
        k = max(tracked.requested, 0)
        info = {"leg": entry.leg, "from_sample": entry.after, "start_cycle": entry.after - tracked.requested + 1,
                "s_request": float(traj.s[k]), "sd_request": float(traj.sd[k]),
                "compute_ms": (tracked.t_pick - tracked.t_request) * 1e3, "attempts": 1,
                "s_start": entry.s_start, "s_stop": entry.s_stop,
                "duration_left": entry.counts.shape[0] * self.period}
        tracked.path_stop = info
        result = run.wait(self.stop_timeout)
        if result is None:
            raise VsgateError(f"the path stop did not come to rest within {self.stop_timeout:g} s")
        at_end = entry.leg == len(legs) - 1 and entry.s_stop >= float(leg.samples.s[-1])
        resumable = result.completed and not at_end
        with self._lock:
            if resumable and self._tracked is tracked:  # not if another execution began meanwhile
                self._resumable = Resumable(tracked.execution_id, legs, entry.leg, entry.s_stop, tracked.factor)
        extra = {} if result.completed else {"message": f"the stop was cut short: {result.cause.message}"}
        return {"stopped": result.completed, "mode": "path", **base, "resumable": resumable, **info, **extra}

    def set_resumable(self, tracked: Tracked, leg: int, s: float) -> None:
        """An override's first part came to rest on the path (its rest came too late): resume continues there."""
        with self._lock:
            if self._tracked is tracked:
                self._resumable = Resumable(tracked.execution_id, tracked.legs, leg, s, tracked.factor)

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
            info = self.overrides.run(tracked, run, f)
        except NoRetiming as exc:
            raise SafetyError(f"override refused: {exc}") from None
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
            self.wait_ready(lg, point.factor)
            samples = self.from_rest(lg, point.factor)
            parts.append(samples)
            legs.append(Leg(lg.request, lg.samples, length=samples.n_samples, key=lg.key, error=lg.error))
        if not parts:
            raise RequestError("resume: nothing to resume (the motion was stopped at its end)")
        for lg in legs:
            lg.ready.set()
        return point, _join(parts), legs

    # ------------------------------------------------------------------ helpers (also the override's)
    def wait_ready(self, leg: Leg, factor: float, wait: float | None = None) -> None:
        """Wait up to ``wait`` (default ``data_timeout``) s for the leg's re-timing data."""
        wait = self.data_timeout if wait is None else wait
        if not leg.ready.wait(wait):
            raise NoRetiming(f"re-timing data not ready after {wait:g} s; try again")
        if leg.key is None:
            raise NoRetiming(leg.error or "no re-timing data")

    def from_rest(self, leg: Leg, factor: float) -> SampledTrajectory:
        """A whole leg from rest at ``factor`` (its own samples at the factor it was planned at)."""
        if abs(factor - leg.planned_factor) < 1e-12 or leg.key is None:
            return leg.samples
        return self.retimers.from_rest(leg.key, factor)


def on_stop(run, entry: Entry) -> Entry:
    """The rest of the stop ``entry`` (spliced in already) from the sample ``run`` sent last."""
    k = max(run.sample, entry.after)
    prepared = run.prepared
    size = len(prepared.payloads) // prepared.n_samples
    rest = prepared.trajectory.window(k + 1, prepared.n_samples)
    return Entry(prepared, k, entry.leg, rest, prepared.counts[k + 1:], prepared.payloads[(k + 1) * size:],
                 float(prepared.trajectory.s[k]), entry.s_stop)


_join = join_samples
