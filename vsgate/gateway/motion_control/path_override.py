"""The live speed override of a running execution, in two splices (for :class:`vsgate.gateway.motion_control.path_control`).

Re-timing the whole rest of a motion at a low factor means sampling it all (ten times its samples at 0.1), which
takes longer than a few servo periods. So an override is spliced in two parts:

1. **first part**, from the stop table (:mod:`vsgate.gateway.motion_control.stop_table`), taken by the loop thread
   at the start of the next cycle whatever the re-timing process is doing: for a slower override the stop
   from the sample sent last (the same minimum admissible s̈ the re-timing at f starts with); for a faster one
   the speed-up part of the highest factor f' ≤ f kept for one of the next ``UP_EVERY`` samples (the largest
   admissible s̈, the same as the re-timing at f until it meets f'·ṡ*, then f'·ṡ* for a while, then a stop
   along the path), so the first changed setpoint goes out within 3 cycles. Only when the table has nothing
   at hand is it computed on request (:func:`vsgate.planner.retiming.stop_batch.first_part`: the rest at f for
   ``FIRST_PART`` s, then a stop along the path), spliced from the sample the loop sends next or soon after
   (the reply's ``start_cycle``). Spliced alone, a first part ends at rest on the path: the execution is
   marked as a path stop until the rest follows.
2. **the rest**: the whole rest of the leg at f from a sample of the first part the loop has not sent yet,
   and the later legs at f, spliced behind it; it replaces the first part's stop. Should it come too late
   (the first part ran out), the motion is at rest on the path and a resume continues it.

Every part is checked against every limit (1.001) before it is handed to the loop, and a stop along the path
asked for meanwhile wins: nothing is spliced after it.
"""
from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np

from vsgate.errors import VsgateError
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.motion_run import SpliceRequest
from vsgate.gateway.motion_control.stop_table import join
from vsgate.streaming.prepared import splice_motion

#: s of the first part before its stop along the path
FIRST_PART = 0.5
#: s an override waits for a leg's re-timing data
OVERRIDE_WAIT = 0.5


class NoRetiming(VsgateError):
    """The motion cannot be re-timed now (no data, the loop did not take it, at its end)."""


class OverrideSplicer:
    """Overrides of ``control``'s executions (a :class:`vsgate.gateway.motion_control.path_control.PathControl`), one at a time."""

    def __init__(self, control):
        self.control = control
        #: s a first part takes to compute and hand over, and the whole rest (moving estimates)
        self.estimate = 0.02
        self.rest_estimate = 0.05
        self._lock = threading.Lock()
        #: set while a first part is computed: the stop tables' feeders leave the re-timing process to it
        self.busy = threading.Event()
        #: set while an override runs: the stop tables' feeders ask for no speed-up parts meanwhile (the rest's
        #: re-timing must not wait behind a batch of them in the re-timing process)
        self.active = threading.Event()
        #: why the last faster override found no speed-up part in the table (its first part was computed)
        self.table_miss = ""

    def run(self, tracked, run, factor: float) -> dict:
        requested, before = run.sample, run.prepared  # what the loop had sent and would send when it came
        with self._lock, _flag(self.active):
            self.table_miss = ""
            if self.slower(tracked, run, factor):
                first = self._first_from_table(tracked, run, factor, requested)
            else:
                first = self._first_up_from_table(tracked, run, factor, requested)
            if first is None and tracked.stopping:  # nothing to compute: the stop wins
                raise NoRetiming("a stop along the path came first")
            if first is None:
                self.busy.set()
                try:
                    first = self._first(tracked, run, factor)
                    first["first_part_kind"], first["table_miss"] = "computed", self.table_miss
                finally:
                    self.busy.clear()
            tracked.factor = factor
            info = {k: v for k, v in first.items() if k != "part"}
            info["effect_cycle"] = first_change(before.counts, run.prepared.counts, requested)
            info.update(self._rest(tracked, run, factor, first))
        return info

    # ------------------------------------------------------------------ 1. the first part
    def slower(self, tracked, run, factor: float) -> bool:
        """True when the sample sent last is faster than ``factor`` × the time-optimal speed there: the override
        starts as the stop along the path does (the minimum admissible s̈), so its first part is that stop."""
        k = max(run.sample, 0)
        traj = run.prepared.trajectory
        leg = tracked.legs[leg_at(tracked.legs, k)]
        return float(traj.sd[k]) > factor * nominal_sd(leg, float(traj.s[k])) * (1.0 + 1e-6)

    def _first_from_table(self, tracked, run, factor: float, requested: int) -> dict | None:
        """The first part of a slower override: the stop from the stop table, spliced by the loop thread at the
        start of the next cycle (a :class:`SpliceRequest` with a ``pick``, as a path stop); None when the table
        has no stop at hand for that sample (then the first part is computed)."""
        c = self.control
        req = SpliceRequest(-1, None)
        box: dict = {}
        req.pick = lambda r: self._pick(tracked, req, r, box)
        t0 = time.perf_counter()
        req = self._hand(tracked, run, req)
        if not req.accepted:
            self.table_miss = req.reason
            return None
        entry = box["entry"]
        tracked.override_stop = (req.prepared, entry)
        leg = tracked.legs[entry.leg]
        part = entry.rest
        short = entry.leg < len(tracked.legs) - 1 or entry.s_stop < float(leg.samples.s[-1])
        leg.length = entry.after - leg.first + 1 + part.n_samples
        for lg in tracked.legs[entry.leg + 1:]:
            lg.first, lg.length = leg.last + 1, 0
        # the rest from the last sample of the stop still at or above the new speed: the same motion as one
        # re-timing at the factor from the request (both decelerate at the minimum admissible s̈ until then)
        below = np.nonzero(part.sd < factor * nominal_sd(leg, part.s) * (1.0 - 1e-9))[0]
        meets = int(below[0]) if below.size else part.n_samples
        return {"leg": entry.leg, "from_sample": entry.after, "start_cycle": entry.after - requested + 1,
                "compute_ms": (time.perf_counter() - t0) * 1e3, "attempts": 1, "s_start": entry.s_start,
                "first_part": part.n_samples, "first_part_kind": "stop table", "part": part, "short": short,
                "rest_at": max(1, meets)}

    def _first_up_from_table(self, tracked, run, factor: float, requested: int) -> dict | None:
        """The first part of a faster override: the speed-up part of the highest factor ≤ ``factor`` from the
        stop table, spliced by the loop thread at the start of the next cycle; None when the table has none at
        hand (then the first part is computed; ``table_miss`` says why)."""
        req = SpliceRequest(-1, None)
        box: dict = {}
        req.pick = lambda r: self._pick_up(tracked, req, r, factor, box)
        t0 = time.perf_counter()
        req = self._hand(tracked, run, req)
        if not req.accepted:
            self.table_miss = req.reason
            return None
        entry = box["entry"]
        legs = tracked.legs
        leg = legs[entry.leg]
        part = entry.rest
        ends_short = entry.leg < len(legs) - 1 or entry.s_stop < float(leg.samples.s[-1])
        leg.length = entry.after - leg.first + 1 + part.n_samples
        for lg in legs[entry.leg + 1:]:
            lg.first, lg.length = leg.last + 1, 0
        return {"leg": entry.leg, "from_sample": entry.after, "start_cycle": entry.after - requested + 1,
                "compute_ms": (time.perf_counter() - t0) * 1e3, "attempts": 1, "s_start": entry.s_start,
                "first_part": part.n_samples, "first_part_kind": "speed-up table", "first_part_factor": entry.factor,
                "part": part, "short": ends_short or entry.factor < factor, "ends_short": ends_short,
                "rest_at": rest_from(leg, part, entry.factor, factor)}

    def _pick_up(self, tracked, req: SpliceRequest, run, factor: float, box: dict) -> bool | None:
        """The loop thread, at the start of a cycle: the speed-up part from one of the next samples, from the
        table (None: not at hand, nothing changes)."""
        return self._take(tracked, req, run, box, lambda: tracked.table.lookup_up(run, factor))

    def _pick(self, tracked, req: SpliceRequest, run, box: dict) -> bool | None:
        """The loop thread, at the start of a cycle: the stop from the sample sent last, from the table (None:
        not at hand, nothing changes; never a quick stop for an override)."""
        return self._take(tracked, req, run, box, lambda: tracked.table.lookup(run))

    def _take(self, tracked, req: SpliceRequest, run, box: dict, lookup) -> bool | None:
        """The entry ``lookup()`` gives ((entry, why)), joined to the running motion into ``req`` (loop thread)."""
        if tracked.stopping:
            req.reason = "a stop along the path came first"
            return None
        if run.last_sample_sent:
            req.reason = "the motion is at its end"
            return None
        entry, why = lookup()
        if entry is None:
            req.reason = why
            return None
        req.after, req.prepared = entry.after, join(run.prepared, entry)
        box["entry"] = entry
        leg = tracked.legs[entry.leg]
        if entry.leg < len(tracked.legs) - 1 or entry.s_stop < float(leg.samples.s[-1]):
            self.control.motion.mark_path_stop(tracked.execution_id, entry.s_stop)  # should the rest come late
        return True

    def _first(self, tracked, run, factor: float) -> dict:
        c = self.control
        period = c.period
        requested = run.sample
        samples = max(1, math.ceil(FIRST_PART / period))
        extra = 0
        for attempt in range(8):
            after = min(max(run.sample + self._ahead(self.estimate) + extra, 0), run.prepared.n_samples - 1)
            traj = run.prepared.trajectory
            index = leg_at(tracked.legs, after)
            leg = tracked.legs[index]
            if index == len(tracked.legs) - 1 and traj.sd[after] == 0.0 and traj.s[after] >= leg.samples.s[-1]:
                raise NoRetiming("the motion is at its end")
            c.wait_ready(leg, factor, min(OVERRIDE_WAIT, c.data_timeout))
            t0 = time.perf_counter()
            s0, sd0 = float(traj.s[after]), float(traj.sd[after])
            part = c.retimers.first_part(leg.key, s0, sd0, factor, samples)
            short = index < len(tracked.legs) - 1 or part.s[-1] < float(leg.samples.s[-1])
            if short:  # alone it ends at rest on the path: so it ends, should the rest come too late
                c.motion.mark_path_stop(tracked.execution_id, float(part.s[-1]))
            req = self._submit(tracked, run, after, part)
            spent = time.perf_counter() - t0
            if req.accepted:
                self.estimate = 0.7 * self.estimate + 0.3 * spent
                leg.length = after - leg.first + 1 + part.n_samples
                for lg in tracked.legs[index + 1:]:
                    lg.first, lg.length = leg.last + 1, 0
                return {"leg": index, "from_sample": after, "start_cycle": after - requested + 1,
                        "compute_ms": spent * 1e3, "attempts": attempt + 1, "s_start": s0,
                        "first_part": part.n_samples, "part": part, "short": short}
            if short and not tracked.stopping:
                c.motion.mark_path_stop(tracked.execution_id, None)
            if run.done or "already sent" not in req.reason:
                raise NoRetiming(f"the motion could not be re-timed: {req.reason}")
            self.estimate = max(self.estimate, spent)  # late: start further ahead, by what it took
            extra += max(1, math.ceil(spent / period))
        raise NoRetiming("the re-timed motion was late for the servo loop 8 times")

    # ------------------------------------------------------------------ 2. the rest behind it
    def _rest(self, tracked, run, factor: float, first: dict) -> dict:
        c = self.control
        period = c.period
        after, part, index = first["from_sample"], first["part"], first["leg"]
        leg = tracked.legs[index]
        later = tracked.legs[index + 1:]
        last = after + part.n_samples  # the first part's last sample (at rest)
        if not first["short"]:
            return {"s_stop": float(part.s[-1]), "duration_left": part.duration + period}
        for lg in later:
            c.wait_ready(lg, factor, min(OVERRIDE_WAIT, c.data_timeout))
        reason = ""
        for attempt in range(6):
            lead = max(2, math.ceil(1.5 * self.rest_estimate / period) + 1)
            a2 = min(max(after + min(first.get("rest_at") or samples_half(part), part.n_samples),
                         run.sample + lead), last)
            if tracked.stopping:
                return {"rest": "a stop along the path came first", "s_stop": float(part.s[-1])}
            if run.done or run.sample >= last:
                break
            t0 = time.perf_counter()
            traj = run.prepared.trajectory
            rest = c.retimers.retime(leg.key, float(traj.s[a2]), float(traj.sd[a2]), factor)
            parts = [rest] + [c.from_rest(lg, factor) for lg in later]
            joined = join_samples(parts)
            req = self._submit(tracked, run, a2, joined)
            spent = time.perf_counter() - t0
            self.rest_estimate = max(0.7 * self.rest_estimate + 0.3 * spent, spent)
            if req.accepted:
                c.motion.mark_path_stop(tracked.execution_id, None)
                leg.length = a2 - leg.first + 1 + rest.n_samples
                first_sample = leg.last + 1
                for lg, p in zip(later, parts[1:]):
                    lg.first, lg.length, first_sample = first_sample, p.n_samples, first_sample + p.n_samples
                return {"rest_from_sample": a2, "rest_attempts": attempt + 1, "s_stop": float(rest.s[-1]),
                        "duration_left": (a2 - after) * period + joined.duration + period}
            reason = req.reason
            if tracked.stopping:
                return {"rest": "a stop along the path came first", "s_stop": float(part.s[-1])}
            if "already sent" not in reason:
                break
        # the first part runs out: the motion comes to rest on the path, and a resume continues it
        result = run.wait(c.stop_timeout)
        if result is not None and result.completed and first.get("ends_short", True):
            c.set_resumable(tracked, index, float(part.s[-1]))
        return {"rest": f"the rest came too late ({reason or 'the first part ran out'}): stopped on the path; "
                        "resume to continue", "s_stop": float(part.s[-1]), "duration_left": part.duration}

    # ------------------------------------------------------------------ helpers
    def _submit(self, tracked, run, after: int, tail) -> SpliceRequest:
        """Hand ``tail`` after sample ``after`` to the loop (checked like a motion first), unless a stop along
        the path came first; returns once the loop answered."""
        req = SpliceRequest(after, splice_motion(run.prepared, after, tail, self.control.profile))
        return self._hand(tracked, run, req)

    def _hand(self, tracked, run, req: SpliceRequest) -> SpliceRequest:
        loop = self.control.motion.loop
        with loop._cond:  # the slot the loop takes requests from; a stop along the path replaces it under it too
            if tracked.stopping:
                req.reason = "a stop along the path came first"
            elif run.done or run is not loop.motion:
                req.reason = "the motion is not running"
            elif run.splice_request is not None:
                req.reason = "another re-timing is being handed over"
            else:
                run.splice_request = req
            if req.reason:
                req.done.set()
                return req
        return loop.await_splice(run, req, 2.0)

    def _ahead(self, estimate: float) -> int:
        """Samples after the last one sent to start from: 0 (the next cycle's) when the part should be handed
        over before that cycle begins, else as many cycles as it is expected to take."""
        loop = self.control.motion.loop
        room = loop.next_cycle_at - loop.clock()
        need = 1.25 * estimate
        if room > need:
            return 0
        return max(1, math.ceil((need - room) / self.control.period))


@contextlib.contextmanager
def _flag(event: threading.Event):
    event.set()
    try:
        yield
    finally:
        event.clear()


def first_change(before: np.ndarray, after: np.ndarray, requested: int) -> int:
    """Cycles from a request (sample ``requested`` sent last) to the first setpoint of ``after`` that differs
    from ``before`` (1: the one the next cycle sends)."""
    n = min(len(before), len(after))
    differs = np.nonzero((before[:n] != after[:n]).any(axis=1))[0]
    return (int(differs[0]) if differs.size else n) - requested


def nominal_sd(leg, s):
    """ṡ of the leg's time-optimal profile at path coordinate(s) ``s`` (its samples, at the factor they were
    planned at, scaled back to 1)."""
    samples = leg.samples
    return np.interp(s, samples.s, samples.sd) / leg.planned_factor


def rest_from(leg, part, part_factor: float, factor: float) -> int:
    """Where (``rest_at``: part index + 1) the rest at ``factor`` is first tried from behind a speed-up part at
    ``part_factor``: the last sample before the part leaves the re-timing at ``factor`` (before it meets
    f'·ṡ* when f' < f; the last one on f·ṡ* before its stop when f' = f; before its stop when it never
    meets its target)."""
    target = part_factor * nominal_sd(leg, part.s)
    on = part.sd >= target * (1.0 - 1e-6)
    on[-1] = False  # the last sample, at rest
    met = np.nonzero(on)[0]
    if not met.size:
        slowing = np.nonzero(part.sdd < 0.0)[0]
        return max(1, int(slowing[0]) if slowing.size else 1)
    if part_factor < factor * (1.0 - 1e-9):
        return max(1, int(met[0]))
    off = np.nonzero(~on[met[0]:])[0]
    return max(1, int(met[0] + off[0]) if off.size else part.n_samples - 1)


def samples_half(part) -> int:
    """Where in the first part the rest is first tried from: half of it (its transition is mostly behind)."""
    return max(1, part.n_samples // 2)


def leg_at(legs: list, sample: int) -> int:
    """Index of the leg (``first``, ``last``) holding execution sample ``sample`` (the last leg past the end)."""
    for i, leg in enumerate(legs):
        if leg.first <= sample <= leg.last:
            return i
    return len(legs) - 1


def join_samples(parts: list[SampledTrajectory]) -> SampledTrajectory:
    """Samples one after the other (each part's first sample one period after the previous part's last)."""
    if len(parts) == 1:
        return parts[0]
    out = {}
    for name in ("q", "qd", "qdd", "tau", "s", "sd", "sdd"):
        arrays = [getattr(p, name) for p in parts]
        out[name] = None if any(a is None for a in arrays) else np.concatenate(arrays, axis=0)
    return SampledTrajectory(period=parts[0].period, **out)
