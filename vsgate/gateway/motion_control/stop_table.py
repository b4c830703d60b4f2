"""The stop table of a running execution: a stop along the path for every sample ahead of the servo loop,
checked and ready in the servo process, so that the loop thread itself hands a path stop over at the start
of the cycle after the request, without a computation or a round trip on the way.

:class:`StopTable` is filled by its feeder thread (in the gateway process): for the samples from the one the
loop sent last to ``ahead`` s beyond it, nearest first, it asks the re-timing process for the stops from
their states (s, ṡ) in batches (:meth:`vsgate.gateway.motion_control.retime_worker.LocalRetimers.stops`), which answers
each prepared as the loop will send it (:func:`prepare_tail`: counts, limits and the first step checked
against that sample, as :func:`vsgate.streaming.prepared.splice_motion` does, with this gateway's profile),
so that this process only keeps them. The first batch is there before the
execution is handed to the loop (:meth:`StopTable.fill_first`).

A path stop is a :class:`vsgate.streaming.motion_run.SpliceRequest` whose ``pick`` runs in the loop thread at
the start of the next cycle (:meth:`StopTable.pick`): the stop from the sample the loop sent last, joined to
the running motion (a copy of the arrays, well under a millisecond), so the first re-timed setpoint goes out
in that very cycle; when there is none for that sample (the table not filled that far, the leg without
re-timing data, a stop that failed its check) the loop quick-stops in that same cycle and the request says
why. Entries belong to the samples they were prepared against: a splice (an override) makes them stale, and
the feeder starts again from the new samples.

**Speed-up parts** sit beside the stops while the motion runs below full speed (the factor in force under
1): for every ``UP_EVERY``-th sample up to ``UP_AHEAD`` s ahead of the loop, the first splice of an override
that raises the speed, for the factors of :func:`ladder` (the part accelerates at the largest admissible s̈
towards f·ṡ*, follows it for ``UP_HORIZON`` s, then stops along the path:
:func:`vsgate.planner.retiming.speedup_batch.speedup_tails`), prepared as the stops are. An override to f
takes, in the loop thread at the start of the next cycle, the part of the highest factor ≤ f from the nearest
of the next ``UP_EVERY`` samples (:meth:`StopTable.lookup_up`): its first setpoint goes out within
``UP_EVERY`` cycles whatever the re-timing process is doing. They are asked for once the stops are
``LEAD`` s ahead (a stop comes first).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from drivers.cia402_objects import RPDO1_STRUCT
from vsgate.errors import SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import VELOCITY_TOLERANCE, Profile
from vsgate.streaming.busload import check_bus_load
from vsgate.streaming.checks import check_shape, count_limits, max_step_counts, to_counts
from vsgate.streaming.prepared import PreparedMotion, build_payloads, prepare_motion

log = logging.getLogger(__name__)

#: s of samples ahead of the loop whose stops are kept ready
AHEAD = 0.6
#: stops asked of the re-timing process per message (nearest first); computed in this process (no re-timing
#: process: tests, debugging) a few at a time, so the GIL is let go between them
BATCH = 16
LOCAL_BATCH = 4
#: s of samples whose stops are there before an execution is handed to the loop
STAGE_LEAD = 0.2
#: s ahead filled as fast as it goes (beyond it, up to AHEAD, at twice the loop's pace)
LEAD = 0.3

#: a speed-up part for every UP_EVERY-th sample (an override then takes effect within UP_EVERY cycles), up to
#: UP_AHEAD s ahead of the loop, UP_BATCH of them per message; each accelerates and follows f·ṡ* for UP_HORIZON s
UP_EVERY = 3
UP_AHEAD = 0.3
UP_BATCH = 6
UP_HORIZON = 0.15
#: the speed-up parts' factors, as fractions of the way from the factor in force to full speed (an override
#: below the first one has its first part computed on request); factors in force at or above FULL_SPEED have none
UP_STEPS = (0.25, 0.5, 1.0)
FULL_SPEED = 0.99

ARRAYS = ("q", "qd", "qdd", "tau", "s", "sd", "sdd")


@dataclass
class Nominal:
    """The execution's samples as planned, before the loop has them (the legs end to end, their counts)."""

    trajectory: SampledTrajectory
    counts: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.counts.shape[0])


@dataclass
class Entry:
    """The stop from sample ``after`` of ``base``: its samples and payloads after ``after``."""

    base: object
    after: int
    leg: int
    rest: SampledTrajectory
    counts: np.ndarray
    payloads: bytes
    s_start: float
    s_stop: float
    #: the override factor of a speed-up part (0: a stop)
    factor: float = 0.0


def ladder(factor: float) -> tuple[float, ...]:
    """The factors of the speed-up parts kept while ``factor`` is in force: ``UP_STEPS`` of the way from it to
    full speed (none at full speed)."""
    if factor >= FULL_SPEED:
        return ()
    return tuple(round(factor + step * (1.0 - factor), 6) for step in UP_STEPS)


def prepare_tail(head: SampledTrajectory, held: np.ndarray, tail: SampledTrajectory,
                 profile: Profile) -> tuple[SampledTrajectory, np.ndarray, bytes]:
    """``tail`` after the one sample ``head`` (whose targets are ``held``) checked as the loop will send it
    (limits on the counts, the first step from ``head`` as held): (samples, counts, payloads) of the tail alone."""
    joined = SampledTrajectory(period=head.period, **{k: None if getattr(head, k) is None or getattr(tail, k) is None
                                                      else np.concatenate([getattr(head, k), getattr(tail, k)])
                                                      for k in ARRAYS})
    part = prepare_motion(joined, profile, held)
    size = part.counts.shape[1] * RPDO1_STRUCT.size
    return part.trajectory.window(1, part.n_samples), part.counts[1:], part.payloads[size:]


def prepared_stops(tails: list, heads: SampledTrajectory, held: np.ndarray, profile: Profile) -> list:
    """Per tail (a stop from the state of head sample j, or an error message): (samples, counts, payloads,
    s_stop) as :func:`prepare_tail` makes them, all in one pass (one conversion to counts, one limit check, one
    payload build for the whole batch, the steps checked within each stop only), or why not (a str); a batch
    with a refusal is prepared stop by stop, so that each refusal names its own sample."""
    good = [j for j, tail in enumerate(tails) if not isinstance(tail, str)]
    if not good:
        return list(tails)
    pieces = [heads.window(j, j + 1) for j in good]
    runs = [SampledTrajectory(period=heads.period, **{k: None if getattr(h, k) is None or getattr(tails[j], k) is None
                                                      else np.concatenate([getattr(h, k), getattr(tails[j], k)])
                                                      for k in ARRAYS}) for h, j in zip(pieces, good)]
    sizes = np.array([r.n_samples for r in runs])
    whole = SampledTrajectory(period=heads.period, **{k: None if getattr(runs[0], k) is None
                                                      else np.concatenate([getattr(r, k) for r in runs]) for k in ARRAYS})
    try:
        check_shape(whole, profile)
        counts = to_counts(whole, profile)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        if not np.array_equal(counts[starts], np.asarray(held)[good]):
            raise SafetyError("a stop's first setpoint is not the sample it starts from")
        _check_limits_within(whole, counts, starts, profile)
        check_bus_load(profile, heads.period)
        payloads = build_payloads(counts)
    except Exception:  # noqa: BLE001 - one at a time, each refusal naming its own sample
        return [tail if isinstance(tail, str) else _one(heads, held, j, tail, profile) for j, tail in enumerate(tails)]
    out = list(tails)
    size = counts.shape[1] * RPDO1_STRUCT.size
    for n, (j, a, m) in enumerate(zip(good, starts, sizes)):
        rest = whole.window(int(a) + 1, int(a + m))
        out[j] = (rest, counts[a + 1:a + m], payloads[(a + 1) * size:(a + m) * size], float(tails[j].s[-1]))
    return out


def _one(heads: SampledTrajectory, held: np.ndarray, j: int, tail: SampledTrajectory, profile: Profile):
    try:
        return (*prepare_tail(heads.window(j, j + 1), held[j], tail, profile), float(tail.s[-1]))
    except Exception as exc:  # noqa: BLE001 - this sample's stop is a quick stop, saying why
        return str(exc)


def _check_limits_within(whole: SampledTrajectory, counts: np.ndarray, starts: np.ndarray, profile: Profile) -> None:
    """:func:`vsgate.streaming.checks.check_limits` on stops laid end to end: position limits (counts, as 0x607D),
    qd, and the steps between consecutive setpoints of the same stop (not from one stop to the next)."""
    lim = count_limits(profile)
    if (counts < lim[:, 0]).any() or (counts > lim[:, 1]).any():
        raise SafetyError("a stop leaves the position limits")
    steps = np.abs(np.diff(counts, axis=0)) > max_step_counts(profile, whole.period)
    steps[starts[1:] - 1] = False  # from the last sample of one stop to the first of the next: no step
    if steps.any():
        raise SafetyError("a stop exceeds the velocity limit between setpoints")
    if whole.qd is not None and (np.abs(whole.qd) > profile.velocity_limits * (1.0 + VELOCITY_TOLERANCE)).any():
        raise SafetyError("a stop exceeds the velocity limit (qd)")


def join(base: PreparedMotion, entry: Entry) -> PreparedMotion:
    """``base`` up to sample ``entry.after``, then the entry's samples (what :func:`splice_motion` builds)."""
    k = entry.after + 1
    size = base.counts.shape[1] * RPDO1_STRUCT.size
    traj = base.trajectory
    arrays = {name: None if getattr(traj, name) is None or getattr(entry.rest, name) is None
              else np.concatenate([getattr(traj, name)[:k], getattr(entry.rest, name)]) for name in ARRAYS}
    return PreparedMotion(SampledTrajectory(period=traj.period, **arrays), np.vstack([base.counts[:k], entry.counts]),
                          base.payloads[:k * size] + entry.payloads, base.bus_load)


class StopTable:
    """Stops ready for the samples ahead of one execution (see the module docstring).

    legs: the execution's :class:`vsgate.gateway.motion_control.path_control.Leg` list (``first``, ``length``, ``key``,
    ``ready``); retimers: the re-timing process's interface; run: a callable answering the execution's
    :class:`MotionRun` once the loop has it (None before).
    """

    def __init__(self, profile: Profile, legs: list, retimers, run: Callable[[], object | None],
                 ahead: float = AHEAD, batch: int | None = None, paused: Callable[[], bool] = lambda: False,
                 factor: Callable[[], float] = lambda: 1.0, ups_paused: Callable[[], bool] = lambda: False):
        self.profile = profile
        self.legs = legs
        self.retimers = retimers
        self._run = run
        self.window = max(1, math.ceil(ahead / profile.servo_period))
        self.batch = batch or (LOCAL_BATCH if getattr(retimers, "local", False) else BATCH)
        #: True while an override's first part has the re-timing process (the feeder waits)
        self.paused = paused
        #: the override factor in force (the speed-up parts are for factors above it)
        self.factor = factor
        #: True while an override runs (no speed-up parts asked for meanwhile: its rest comes first)
        self.ups_paused = ups_paused
        self.entries: dict[int, Entry] = {}
        #: anchor sample -> {factor: speed-up part}, and anchor -> why it has none
        self.ups: dict[int, dict[float, Entry]] = {}
        self.up_errors: dict[int, str] = {}
        self.up_window = max(UP_EVERY, math.ceil(UP_AHEAD / profile.servo_period))
        #: sample -> why there is no stop for it (a stop that failed its check)
        self.errors: dict[int, str] = {}
        self.nominal: Nominal | None = None
        self.closed = threading.Event()
        self._base: object | None = None
        self._thread: threading.Thread | None = None
        #: stops at hand so far, and the seconds the feeder waited for them (re-timing process)
        self.stats = {"stops": 0, "compute_s": 0.0, "ups": 0, "up_compute_s": 0.0}

    # ------------------------------------------------------------------ feeding
    def set_nominal(self, samples: SampledTrajectory) -> None:
        self.nominal = Nominal(samples, to_counts(samples, self.profile))
        self._base = self.nominal

    def fill_first(self, timeout: float) -> bool:
        """The stops of the first batch of samples, before the execution is handed to the loop (the legs'
        re-timing data waited for up to ``timeout`` s); True if they are there."""
        deadline = time.monotonic() + timeout
        for leg in self.legs:
            if not leg.ready.wait(max(0.0, deadline - time.monotonic())):
                return False
        lead = min(self.nominal.n_samples, max(1, math.ceil(STAGE_LEAD / self.profile.servo_period)))
        while self.covered(0) < lead and time.monotonic() < deadline and self._fill_once(self.nominal, -1):
            pass
        return 0 in self.entries

    def start(self) -> "StopTable":
        self._thread = threading.Thread(target=self._feed, name="vsgate-stop-table", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self.closed.set()

    def _feed(self) -> None:
        """Up to ``LEAD`` s ahead of the loop as fast as it goes, beyond it at twice the loop's pace (the work
        shares the process with the loop thread, and in tests with the simulated drives)."""
        period = self.profile.servo_period
        lead = max(1, math.ceil(LEAD / period))
        while not self.closed.is_set():
            run = self._run()
            if run is not None and run.done:
                return
            base = self.nominal if run is None or (run.splices == 0 and self.nominal is not None) else run.prepared
            k = -1 if run is None else run.sample
            if self.paused():
                time.sleep(0.001)
                continue
            try:
                busy = self._fill_once(base, k)
                if not busy or self.covered(max(k, 0)) >= lead:  # the stops first
                    busy = self._fill_ups(base, k) or busy
            except Exception as exc:  # noqa: BLE001 - a stop then is a quick stop, which says why
                log.warning("stop table: %s", exc)
                busy = False
            if not busy:
                time.sleep(min(0.05, max(period, self.window * period / 8)))
            elif self.covered(max(k, 0)) >= lead and self.ups_ahead(max(k, 0)) >= self.up_window // 2:
                time.sleep(self.batch * period / 2)  # (speed-up parts less than half their window ahead: no rest)

    def ups_ahead(self, k: int) -> int:
        """Samples from ``k`` on whose anchors have their speed-up parts (or a reason for none) at hand, one
        anchor after the other; the whole window when none are wanted (full speed, an override running)."""
        if not ladder(float(self.factor())) or self.ups_paused():
            return self.up_window
        a = -(-k // UP_EVERY) * UP_EVERY
        while a in self.ups or a in self.up_errors:
            a += UP_EVERY
        return a - k

    def covered(self, k: int, base=None) -> int:
        """Samples from ``k`` on whose stops are at hand, one after the other (prepared against ``base``, when
        given: the samples running)."""
        n = 0
        while True:
            entry = self.entries.get(k + n)
            if entry is None or (base is not None and entry.base is not base):
                return n
            n += 1

    def _fill_once(self, base, k: int) -> bool:
        """One batch of the missing stops nearest to sample ``k``; False when none is missing."""
        if base is not self._base:  # new samples (a splice): the stops of the old ones are stale
            self.entries, self.errors, self._base = {}, {}, base
            self.ups, self.up_errors = {}, {}
        for idx in [i for i in list(self.entries) if i < k]:
            self.entries.pop(idx, None)
        lo = max(k, 0)
        want = [i for i in range(lo, min(lo + self.window, base.n_samples))
                if i not in self.entries and i not in self.errors]
        if not want:
            return False
        leg_index = self._leg_at(want[0])
        leg = self.legs[leg_index]
        if not leg.ready.is_set() or leg.key is None:
            return False
        want = [i for i in want[:self.batch] if self._leg_at(i) == leg_index]
        t0 = time.perf_counter()
        heads = base.trajectory.window(want[0], want[-1] + 1)
        sel = [i - want[0] for i in want]
        if len(sel) != heads.n_samples:
            heads = SampledTrajectory(period=heads.period, **{k: None if getattr(heads, k) is None
                                                              else getattr(heads, k)[sel] for k in ARRAYS})
        stops = self.retimers.stops(leg.key, heads, base.counts[want], self.profile)
        self.stats["compute_s"] += time.perf_counter() - t0
        for idx, stop in zip(want, stops):
            if self.closed.is_set() or base is not self._base:
                return True
            if isinstance(stop, str):
                self.errors[idx] = stop
                continue
            rest, counts, payloads, s_stop = stop
            self.entries[idx] = Entry(base, idx, leg_index, rest, counts, payloads, float(base.trajectory.s[idx]),
                                      s_stop)
            self.stats["stops"] += 1
        return True

    def _fill_ups(self, base, k: int) -> bool:
        """One batch of the missing speed-up parts nearest to sample ``k`` (every ``UP_EVERY``-th sample, the
        factors of :func:`ladder`); False when none is missing or none is wanted (full speed)."""
        if base is not self._base or self.ups_paused():
            return False
        factors = ladder(float(self.factor()))
        for idx in [i for i in list(self.ups) if i < k - UP_EVERY]:
            self.ups.pop(idx, None)
        lo = max(k, 0)
        first = -(-lo // UP_EVERY) * UP_EVERY
        want = [i for i in range(first, min(lo + self.up_window, base.n_samples), UP_EVERY)
                if i not in self.ups and i not in self.up_errors]
        if not factors or not want or not hasattr(self.retimers, "speedups"):
            return False
        leg_index = self._leg_at(want[0])
        leg = self.legs[leg_index]
        if not leg.ready.is_set() or leg.key is None:
            return False
        want = [i for i in want[:UP_BATCH] if self._leg_at(i) == leg_index]
        t0 = time.perf_counter()
        heads = SampledTrajectory(period=base.trajectory.period, **{
            name: None if getattr(base.trajectory, name) is None else getattr(base.trajectory, name)[want]
            for name in ARRAYS})
        try:
            parts = self.retimers.speedups(leg.key, heads, base.counts[want], self.profile, factors, UP_HORIZON)
        except Exception as exc:  # noqa: BLE001 - those overrides' first parts are computed on request, saying why
            self.up_errors.update({i: f"no speed-up part: {exc}" for i in want})
            return True
        self.stats["up_compute_s"] += time.perf_counter() - t0
        if self.closed.is_set() or base is not self._base:
            return True
        for n, idx in enumerate(want):
            got: dict[float, Entry] = {}
            for f, per_factor in zip(factors, parts):
                part = per_factor[n]
                if isinstance(part, str):
                    continue
                rest, counts, payloads, s_stop = part
                got[f] = Entry(base, idx, leg_index, rest, counts, payloads, float(base.trajectory.s[idx]), s_stop, f)
            if got:
                self.ups[idx] = got
                self.stats["ups"] += len(got)
            else:
                self.up_errors[idx] = next(p[n] for p in parts)
        return True

    def _leg_at(self, sample: int) -> int:
        for i, leg in enumerate(self.legs):
            if leg.first <= sample <= leg.first + leg.length - 1:
                return i
        return len(self.legs) - 1

    # ------------------------------------------------------------------ the loop thread
    def lookup(self, run) -> tuple[Entry | None, str]:
        """The stop from the sample ``run`` sent last, if it is at hand for the samples running (else why not)."""
        k = max(run.sample, 0)
        entry = self.entries.get(k)
        if entry is not None and (entry.base is run.prepared or (entry.base is self.nominal and run.splices == 0)):
            return entry, ""
        if k in self.errors:
            return None, f"the stop from sample {k} failed its check: {self.errors[k]}"
        leg = self.legs[self._leg_at(k)]
        if not leg.ready.is_set():
            return None, "the re-timing data of this motion is not loaded yet"
        if leg.key is None:
            return None, leg.error or "no re-timing data for this motion"
        return None, f"no stop along the path at hand for sample {k} (the stop table is being filled)"

    def lookup_up(self, run, factor: float) -> tuple[Entry | None, str]:
        """The speed-up part for an override to ``factor`` from the nearest of the next ``UP_EVERY`` samples
        (the one sent last first), of the highest factor ≤ ``factor``, if one is at hand for the samples
        running (else why not)."""
        k = max(run.sample, 0)
        for a in range(k, min(k + UP_EVERY, run.prepared.n_samples)):
            parts = self.ups.get(a)
            if not parts:
                continue
            usable = [f for f, e in parts.items() if f <= factor * (1.0 + 1e-9)
                      and (e.base is run.prepared or (e.base is self.nominal and run.splices == 0))]
            if usable:
                return parts[max(usable)], ""
        lowest = min(ladder(float(self.factor())), default=None)
        if lowest is None:
            return None, "no speed-up parts at full speed"
        if factor < lowest:
            return None, f"no speed-up part at hand up to {factor:g} (the lowest kept is {lowest:g})"
        why = next((f": {self.up_errors[a]}" for a in range(k, k + UP_EVERY) if a in self.up_errors), "")
        return None, f"no speed-up part at hand for samples {k} to {k + UP_EVERY - 1}{why}"
