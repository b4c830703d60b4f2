"""Re-timing off the servo process's GIL: the :class:`vsgate.planner.retime.Retimer` of each running leg lives in
one spawned process beside the gateway, which asks it for re-timed samples.

Why a process: a leg's re-timing data is several MB (the path, its rows on every grid point and midpoint) and
building its segment inequalities takes tens of milliseconds; unpickled and built in the gateway process, that
holds the GIL for longer than a servo period and the loop thread overruns. In its own process the only cost on
the gateway side is a small request and the samples coming back (a stop: a few dozen samples).

Messages over one pipe, one at a time (``RetimeWorker`` serialises its callers):
``("load", key, request)`` plans the request again (planning is deterministic) and keeps its Retimer under
``key``, answering a digest of the plan's servo-sample q that the caller compares with the samples streaming;
``("retime", key, s, sd, factor)``, ``("from_rest", key, factor)``, ``("resume", key, s, factor)`` answer
:class:`SampledTrajectory`; ``("drop", key)``. :class:`LocalRetimers` does the same in the calling thread
(``processes=0``, for tests and debugging).

Between messages the process precomputes, for every sample of the legs it holds, the profile of a stop along
the path from that sample's state (s, ṡ), newest leg first, with its checked samples (the first
``CACHED_TAILS`` of a leg; profiles only after them): a path stop requested while the motion follows its plan
is then answered at once. A state that is not a planned sample (after an override) is computed on request.
"""
from __future__ import annotations

import hashlib
import multiprocessing
import threading
from collections import OrderedDict, deque

import numpy as np

from vsgate.errors import VsgateError
from vsgate.gateway.cpus import pin_child
from vsgate.planner.samples import SampledTrajectory

#: legs kept (an execution has at most two; a resumed one reuses them)
KEEP = 8
#: precomputed stops per leg kept as samples (a few dozen each); the rest as (s, x) profiles
CACHED_TAILS = 2000


def q_digest(q: np.ndarray) -> str:
    """A digest of servo-sample positions (rad), to tell that a re-plan is the plan streaming."""
    return hashlib.sha1(np.ascontiguousarray(q, dtype=float).tobytes()).hexdigest()


class LocalRetimers:
    """Retimers by key, in this process (see the module docstring)."""

    def __init__(self):
        self._items: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        #: per key, the (s, ṡ) of planned samples whose stop profile is not computed yet, and those computed
        self._pending: dict[str, deque] = {}
        self._stops: dict[str, dict[tuple[float, float], tuple]] = {}

    def load(self, key: str, request: dict) -> str:
        """Plan ``request``, keep its Retimer under ``key``; the q digest of its servo samples."""
        from vsgate.gateway.planner_pool import retime_request
        from vsgate.planner.planning import cached_profile
        from vsgate.planner.retime import Retimer

        data, samples = retime_request(request)
        if data is None:
            raise VsgateError("the plan is jerk-limited or at another servo period than the drives': no re-timing")
        retimer = Retimer(data, cached_profile(data.profile).model)
        with self._lock:
            self._items[key] = retimer
            self._pending[key] = deque(zip(samples.s.tolist(), samples.sd.tolist()))
            self._stops[key] = {}
            while len(self._items) > KEEP:
                old, _ = self._items.popitem(last=False)
                self._pending.pop(old, None)
                self._stops.pop(old, None)
        return q_digest(samples.q)

    @property
    def pending(self) -> bool:
        return any(self._pending.values())

    def precompute_one(self) -> None:
        """The stop profile of one more planned sample, newest leg first (see the module docstring)."""
        with self._lock:
            key = next((k for k in reversed(self._items) if self._pending.get(k)), None)
            if key is None:
                return
            state = self._pending[key].popleft()
            retimer = self._items[key]
        profile = retimer.profile(state[0], state[1], 0.0)
        cache = self._stops[key]
        # the samples too while the cache is small (a long leg keeps only the profiles of its later stops)
        cache[state] = retimer.sample(*profile, first=1) if len(cache) < CACHED_TAILS else profile

    def _get(self, key: str):
        with self._lock:
            retimer = self._items.get(key)
        if retimer is None:
            raise VsgateError(f"no re-timing data for {key}")
        return retimer

    def retime(self, key: str, s: float, sd: float, factor: float) -> SampledTrajectory:
        retimer = self._get(key)
        stop = self._stops.get(key, {}).get((s, sd)) if factor == 0.0 else None
        if isinstance(stop, SampledTrajectory):
            return stop
        if stop is not None:
            return retimer.sample(*stop, first=1)
        return retimer.retime(s, sd, factor)

    def from_rest(self, key: str, factor: float) -> SampledTrajectory:
        r = self._get(key)
        return r.sample(r.data.s, factor * factor * r.data.x, first=0)

    def resume(self, key: str, s: float, factor: float) -> SampledTrajectory:
        return self._get(key).resume(s, factor)

    def drop(self, key: str) -> None:
        with self._lock:
            self._items.pop(key, None)
            self._pending.pop(key, None)
            self._stops.pop(key, None)

    def ping(self) -> bool:
        """True once ready (the worker process answers after its warm-up)."""
        return True

    def close(self) -> None:
        pass


def _serve(conn, cpus: frozenset[int] | None = None) -> None:
    """The worker process (on ``cpus``, None: as inherited): answer messages until None or the pipe closes."""
    import signal

    import os

    from vsgate.gateway.cpus import pin_this_process
    from vsgate.gateway.planner_pool import PLANNER_NICENESS, die_with_parent, warm_up

    pin_this_process(cpus)
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway decides when its helpers stop
    try:  # precomputing stops is background work next to the servo process, as planning is
        os.nice(PLANNER_NICENESS)
    except OSError:  # pragma: no cover - lowering one's own priority is always allowed on Linux
        pass
    warm_up()  # imports, profiles, models: the first leg loads as fast as the next ones
    local = LocalRetimers()
    while True:
        if local.pending and not conn.poll(0):
            try:
                local.precompute_one()
            except Exception:  # noqa: BLE001 - that stop is computed on request, which then says why
                pass
            continue
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        try:
            reply = ("ok", getattr(local, msg[0])(*msg[1:]))
        except Exception as exc:  # noqa: BLE001 - every error goes back to the caller
            reply = ("error", f"{type(exc).__name__}: {exc}")
        conn.send(reply)


class RetimeWorker:
    """The same interface as :class:`LocalRetimers`, answered by one spawned process (see the module docstring).
    A call that finds the process dead raises VsgateError and starts a new one for the next call."""

    def __init__(self, timeout: float = 30.0, cpus: frozenset[int] | None = None):
        self.timeout = timeout
        self.cpus = cpus  # where the process runs (vsgate.gateway.cpus; None: as inherited)
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._closed = False
        self._start()

    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe()
        self._process = self._ctx.Process(target=_serve, args=(child, self.cpus), name="vsgate-retimer",
                                          daemon=True)
        self._process.start()
        pin_child(self._process.pid, self.cpus)
        child.close()

    def _call(self, *msg):
        if self._closed:
            raise VsgateError("the re-timing process is shut down")
        with self._lock:
            if self._closed:
                raise VsgateError("the re-timing process is shut down")
            try:
                self._conn.send(msg)
                if not self._conn.poll(self.timeout):
                    raise EOFError("no answer")
                kind, value = self._conn.recv()
            except (EOFError, OSError) as exc:
                self._restart()
                raise VsgateError(f"the re-timing process failed ({exc}); it was restarted") from None
        if kind == "error":
            raise VsgateError(value)
        return value

    def _restart(self) -> None:
        try:
            self._process.kill()
            self._process.join(1.0)
            self._conn.close()
        except Exception:  # noqa: BLE001 - replacing a broken worker must not fail
            pass
        self._start()

    def load(self, key: str, request: dict) -> str:
        return self._call("load", key, request)

    def retime(self, key: str, s: float, sd: float, factor: float) -> SampledTrajectory:
        return self._call("retime", key, float(s), float(sd), float(factor))

    def from_rest(self, key: str, factor: float) -> SampledTrajectory:
        return self._call("from_rest", key, float(factor))

    def resume(self, key: str, s: float, factor: float) -> SampledTrajectory:
        return self._call("resume", key, float(s), float(factor))

    def drop(self, key: str) -> None:
        self._call("drop", key)

    def ping(self) -> bool:
        """Wait until the process has warmed up and answers."""
        return self._call("ping")

    def close(self) -> None:
        self._closed = True
        with self._lock:
            try:
                self._conn.send(None)
            except OSError:
                pass
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(1.0)
            self._conn.close()
