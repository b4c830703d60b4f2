"""Re-timing off the servo process's GIL: the :class:`vsgate.planner.retiming.retime.Retimer` of each running leg lives in
one spawned process beside the gateway, which asks it for re-timed samples.

Why a process: a leg's re-timing data is several MB (the path, its rows on every grid point and midpoint) and
building its segment inequalities takes tens of milliseconds; unpickled and built in the gateway process, that
holds the GIL for longer than a servo period and the loop thread overruns. In its own process the only cost on
the gateway side is a small request and the samples coming back (a stop: a few dozen samples).

Messages over one pipe, one at a time (``RetimeWorker`` serialises its callers):
``("load", key, request)`` plans the request again (planning is deterministic) and keeps its Retimer under
``key``, answering a digest of the plan's servo-sample q that the caller compares with the samples streaming;
``("retime", key, s, sd, factor)``, ``("first_part", key, s, sd, factor, samples)``, ``("from_rest", key, factor)``,
``("resume", key, s, factor)`` answer
:class:`SampledTrajectory`; ``("drop", key)``. :class:`LocalRetimers` does the same in the calling thread
(``processes=0``, for tests and debugging).

``("stops", key, heads, held, profile)`` answers the stops along the path from the states (s, ṡ) of a batch of
samples at once (:func:`vsgate.planner.retiming.stop_batch.stop_tails`: a few tenths of a millisecond each, where one
:meth:`Retimer.retime` takes milliseconds), each prepared as the servo loop sends it (counts, payloads, checked
with the gateway's profile, given once by ``("set_profile", profile)``) or an error message: the gateway's stop
table asks for the samples ahead of the servo loop (:mod:`vsgate.gateway.motion_control.stop_table`) and only keeps them.
``("speedups", key, heads, held, profile, factors, horizon)`` answers, per factor, the speed-up parts from those
states (:func:`vsgate.planner.retiming.speedup_batch.speedup_tails`: an override's first splice when it raises
the speed), prepared the same way.

The process runs at the gateway's priority, not at the planners' niceness: the stops it computes are what a
path stop is handed over from, and a planner burst must not hold them back (the work is bounded: a batch of
stops per few servo cycles while a motion runs, nothing while idle).
"""
from __future__ import annotations

import hashlib
import multiprocessing
import threading
from collections import OrderedDict

import numpy as np

from vsgate.errors import VsgateError
from vsgate.gateway.cpus import pin_child
from vsgate.gateway.priority import normal_scheduling
from vsgate.planner.samples import SampledTrajectory

#: legs kept (an execution has at most two; a resumed one reuses them)
KEEP = 8


def q_digest(q: np.ndarray) -> str:
    """A digest of servo-sample positions (rad), to tell that a re-plan is the plan streaming."""
    return hashlib.sha1(np.ascontiguousarray(q, dtype=float).tobytes()).hexdigest()


class LocalRetimers:
    """Retimers by key, in this process (see the module docstring)."""

    #: computed in the calling process (its callers keep batches small: the GIL)
    local = True

    def __init__(self):
        self._items: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        self._profile = None

    def set_profile(self, profile) -> None:
        """The gateway's profile, for preparing stops as its servo loop sends them."""
        self._profile = profile

    def load(self, key: str, request: dict) -> str:
        """Plan ``request``, keep its Retimer under ``key``; the q digest of its servo samples."""
        from vsgate.gateway.planning.planner_pool import retime_request
        from vsgate.planner.planning import cached_profile
        from vsgate.planner.retiming.retime import Retimer

        data, samples = retime_request(request)
        if data is None:
            raise VsgateError("the plan is jerk-limited or at another servo period than the drives': no re-timing")
        retimer = Retimer(data, cached_profile(data.profile).model)
        with self._lock:
            self._items[key] = retimer
            while len(self._items) > KEEP:
                self._items.popitem(last=False)
        return q_digest(samples.q)

    def _get(self, key: str):
        with self._lock:
            retimer = self._items.get(key)
        if retimer is None:
            raise VsgateError(f"no re-timing data for {key}")
        return retimer

    def retime(self, key: str, s: float, sd: float, factor: float) -> SampledTrajectory:
        if factor == 0.0:
            from vsgate.planner.retiming.stop_batch import check_tail, stop_tails

            return check_tail(stop_tails(self._get(key), np.array([s]), np.array([sd]))[0])
        return self._get(key).retime(s, sd, factor)

    def stops(self, key: str, heads: SampledTrajectory, held: np.ndarray, profile) -> list:
        """The stops along the path from the state (s, ṡ) of every sample of ``heads`` (whose targets are
        ``held``, counts), each prepared as the servo loop sends it with ``profile`` (the gateway's):
        :func:`vsgate.gateway.motion_control.stop_table.prepared_stops`."""
        from vsgate.gateway.motion_control.stop_table import prepared_stops
        from vsgate.planner.retiming.stop_batch import stop_tails

        tails = stop_tails(self._get(key), np.asarray(heads.s, float), np.asarray(heads.sd, float))
        return prepared_stops(tails, heads, np.asarray(held), profile if profile is not None else self._profile)

    def speedups(self, key: str, heads: SampledTrajectory, held: np.ndarray, profile, factors, horizon: float) -> list:
        """Per factor of ``factors``, the speed-up parts from the state of every sample of ``heads`` (accelerate
        towards f·ṡ*, follow it ``horizon`` s, stop along the path), each prepared as the servo loop sends it
        (:func:`vsgate.gateway.motion_control.stop_table.prepared_stops`) or why there is none (a str)."""
        from vsgate.gateway.motion_control.stop_table import prepared_stops
        from vsgate.planner.retiming.speedup_batch import speedup_tails_many

        tails = speedup_tails_many(self._get(key), heads.s, heads.sd, factors, float(horizon))
        profile = profile if profile is not None else self._profile
        return [prepared_stops(per_factor, heads, np.asarray(held), profile) for per_factor in tails]

    def first_part(self, key: str, s: float, sd: float, factor: float, samples: int) -> SampledTrajectory:
        """An override's first splice: the rest at ``factor`` for ``samples`` samples, then a stop along the
        path from there (:func:`vsgate.planner.retiming.stop_batch.first_part`)."""
        from vsgate.planner.retiming.stop_batch import first_part

        return first_part(self._get(key), s, sd, factor, samples)

    def from_rest(self, key: str, factor: float) -> SampledTrajectory:
        r = self._get(key)
        return r.sample(r.data.s, factor * factor * r.data.x, first=0)

    def resume(self, key: str, s: float, factor: float) -> SampledTrajectory:
        return self._get(key).resume(s, factor)

    def drop(self, key: str) -> None:
        with self._lock:
            self._items.pop(key, None)

    def ping(self) -> bool:
        """True once ready (the worker process answers after its warm-up)."""
        return True

    def close(self) -> None:
        pass


def _serve(conn, cpus: frozenset[int] | None = None, profile: str | None = None) -> None:
    """The worker process (on ``cpus``, None: as inherited): answer messages until None or the pipe closes.
    ``profile``: the one profile to warm up (None: every shipped one)."""
    import signal

    from vsgate.gateway.cpus import pin_this_process
    from vsgate.gateway.planning.planner_pool import PLANNER_NICENESS, _lower_priority, die_with_parent

    pin_this_process(cpus)
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway decides when its helpers stop
    if profile is None:  # every shipped profile, as the planners: at their niceness, in a thread (Linux nices
        # threads one by one; a warm-up at full priority takes a CPU while the drives start)
        warm = threading.Thread(target=lambda: (_lower_priority(PLANNER_NICENESS), _warm(None)),
                                name="vsgate-retime-warm-up")
        warm.start()
        warm.join()
    # with the gateway's profile given, nothing is warmed up: the first leg loads the profile itself (about a
    # second, before that execution is handed to the loop), and no warm-up thread at the planners' niceness
    # holds the GIL that a load or a batch of stops waits for
    local = LocalRetimers()
    while True:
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


def _warm(profile: str | None) -> None:
    """Imports, the profile's model and a tiny plan on it (every shipped profile without one)."""
    from vsgate.gateway.planning.planner_pool import warm_up

    if profile is None:
        warm_up()
        return
    try:
        import vsgate
        from vsgate.planner.planning import cached_profile

        home = cached_profile(profile).home.tolist()
        step = [q + 0.05 for q in home]
        vsgate.plan({"profile": profile, "path": {"kind": "joint", "waypoints": [home, step]}, "grid": 20})
    except Exception:  # noqa: BLE001 - a profile the planner cannot load is refused at the first load, saying why
        pass


class RetimeWorker:
    """The same interface as :class:`LocalRetimers`, answered by one spawned process (see the module docstring).
    A call that finds the process dead raises VsgateError and starts a new one for the next call."""

    def __init__(self, timeout: float = 30.0, cpus: frozenset[int] | None = None, profile: str | None = None):
        self.timeout = timeout
        self.cpus = cpus  # where the process runs (vsgate.gateway.cpus; None: as inherited)
        self.profile = profile  # the profile to warm up (None: every shipped one)
        self._profile_sent = None
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._closed = False
        self._start()

    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe()
        self._process = self._ctx.Process(target=_serve, args=(child, self.cpus, self.profile), name="vsgate-retimer",
                                          daemon=True)
        with normal_scheduling():  # not the gateway threads' SCHED_FIFO (vsgate.gateway.priority)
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
        self._profile_sent = None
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

    def stops(self, key: str, heads: SampledTrajectory, held: np.ndarray, profile) -> list:
        if profile is not self._profile_sent:  # once per profile: the worker keeps it
            self._call("set_profile", profile)
            self._profile_sent = profile
        return self._call("stops", key, heads, held, None)

    def speedups(self, key: str, heads: SampledTrajectory, held: np.ndarray, profile, factors, horizon: float) -> list:
        if profile is not self._profile_sent:
            self._call("set_profile", profile)
            self._profile_sent = profile
        return self._call("speedups", key, heads, held, None, tuple(map(float, factors)), float(horizon))

    def first_part(self, key: str, s: float, sd: float, factor: float, samples: int) -> SampledTrajectory:
        return self._call("first_part", key, float(s), float(sd), float(factor), int(samples))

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
            # an idle worker ends at once on None; one still importing or warming up reads it only after that
            # (seconds), and holds nothing worth waiting for: terminate it rather than hold every close
            self._process.join(0.5)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(2.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(1.0)
            self._conn.close()
