"""Gateway benchmark on loopback: every figure is reported beside a baseline measured in the same run.

1. Plan-request latency over Zenoh (median, p99) vs. a bare Zenoh echo queryable, and vs. the same
   request planned locally with ``vsgate.plan``, alternating with it (so the gateway's own overhead is
   visible; target: at most 1 ms at the median, printed PASS/MISS). Both sides plan the same request at
   the same grid and servo period; the gateway side also encodes the reply (in the planner process),
   hands it over and decodes it in the client, which is the overhead measured. The echo is timed twice:
   back to back, and alternating with local plans as the gateway plans are (``echo_after_plan``: what a
   Zenoh round trip costs once its threads have slept while this process computed, part of the overhead).
   The gateway runs as ``vsgate serve`` runs it, with the CPU split (:mod:`vsgate.gateway.cpus`: this process
   on one CPU, the express planner on the others); the client is in this process too, so it shares that
   CPU. Its peer, ``gateway_plan_no_cpu_split``, is the same measurement on a gateway without the split, and
   ``gateway_plan_client_process`` the same again with the client (and its local plans) in a process of its
   own on any CPU, as a client on the same machine runs: each process's Zenoh has its own threads there.
2. Plans per second with 8 concurrent clients (each its own Zenoh session) vs. 1 client.
3. Servo-cycle lateness in the gateway process while 8 clients plan at full rate, beside the
   lateness with no clients: (a) the real CSP streamer's own statistics, streaming to the profile's
   simulated drives in the gateway's process, and (b) a bare probe thread without any bus work. The probe is an absolute-deadline sleep at the profile's servo period,
   SCHED_FIFO when allowed, as the CSP streamer does.

    .venv/bin/python tools/bench_gateway.py [--profile ur10] [--seconds 5] > docs/bench-gateway.json

Figures are ratios against the baselines; absolute times depend on the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time

import numpy as np
import zenoh

from vsgate.gateway.client import Client
from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

#: issue 11: a plan over Zenoh costs at most this much more than in-process (median, ms)
OVERHEAD_TARGET_MS = 1.0


def joint_request(profile, k: int = 0) -> dict:
    """A small joint-space request around the profile's home pose (varied by ``k``)."""
    home = np.asarray(profile.home, dtype=float)
    lo, hi = profile.position_limits[:, 0], profile.position_limits[:, 1]
    offset = 0.3 + 0.01 * (k % 10)
    wps = [np.clip(home + d, lo + 0.05, hi - 0.05).tolist() for d in (-offset / 2, 0.0, offset / 2)]
    return {"profile": profile.name, "path": {"kind": "joint", "waypoints": wps}, "grid": 200}


def percentiles(samples: list[float]) -> dict:
    arr = np.asarray(samples)
    return {"median_ms": float(np.median(arr) * 1e3), "p99_ms": float(np.percentile(arr, 99) * 1e3), "n": len(arr)}


def time_calls(fn, n: int) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


class ServoProbe:
    """A thread waking at absolute deadlines every ``period`` s; records how late each wake-up is (s)."""

    def __init__(self, period: float):
        self.period = period
        self.lateness: list[float] = []
        self.realtime = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import os

        try:  # what the CSP streamer asks for during a run
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
            self.realtime = True
        except (AttributeError, PermissionError, OSError):
            self.realtime = False
        next_t = time.perf_counter() + self.period
        while not self._stop.is_set():
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.lateness.append(max(0.0, time.perf_counter() - next_t))
            next_t += self.period

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def summary(self) -> dict:
        arr = np.asarray(self.lateness)
        return {"cycles": len(arr), "median_ms": float(np.median(arr) * 1e3),
                "p99_ms": float(np.percentile(arr, 99) * 1e3), "max_ms": float(arr.max() * 1e3),
                "late_over_half_period": int(np.sum(arr > self.period / 2)), "sched_fifo": self.realtime}


def run_clients(endpoint: str, robot: str, profile, n_clients: int, seconds: float) -> dict:
    counts = [0] * n_clients
    errors = [0] * n_clients
    stop = threading.Event()

    def worker(i: int) -> None:
        with Client(robot, connect=[endpoint], timeout=60) as c:
            k = 0
            while not stop.is_set():
                try:
                    c.plan(joint_request(profile, k))
                    counts[i] += 1
                except Exception:  # noqa: BLE001 - busy etc. counted, not fatal
                    errors[i] += 1
                k += 1

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return {"clients": n_clients, "plans": sum(counts), "errors": sum(errors), "plans_per_s": sum(counts) / elapsed}


#: the stages of one plan request, in the order a request passes them (see plan_stages)
STAGES = ("client_to_callback", "callback_to_planner", "planner_call", "planner_to_reply", "reply", "reply_to_client")


def plan_stages(gw, client, profile, n: int) -> dict:
    """Where a plan request's time goes, median per stage (ms), timed apart from the figures above (the
    stamps wrap gateway internals): client query -> Zenoh callback -> request written to a planner process
    (by the callback itself when a worker is idle, else by the plan lane thread) -> planner call (the
    worker's wake-up, planning, the result back and decoded) -> reply handed to Zenoh -> reply in the
    client. ``planner_call_minus_local`` is the planner call less the same plan in-process (alternating);
    ``lane_start_after_send`` when the lane thread started the job, from the request's write (it overlaps
    the planning when the callback wrote the request); ``direct`` the share of requests the callback wrote."""
    import vsgate.gateway.planning.plan_queries as queries
    import vsgate.gateway.planning.planner_pool as pool
    import vsgate.gateway.service as service

    stamps: dict[str, float] = {}
    originals = {"dispatch": queries.PlanHandlers._dispatch_plan, "send": pool.Dispatched.__init__,
                 "call": pool.Planner._call, "collect": pool.Planner._collect, "reply_ok": service.reply_ok}

    def stamp(name):
        stamps[name] = time.perf_counter()

    def dispatch(self, query):
        stamp("callback")
        return originals["dispatch"](self, query)

    def send(self, *args):  # Dispatched.__init__ writes the request
        stamp("planner_in")
        stamps["direct"] = stamps["planner_in"]
        return originals["send"](self, *args)

    def call(self, *args):
        stamp("planner_in")
        return originals["call"](self, *args)

    def collect(self, *args):
        try:
            return originals["collect"](self, *args)
        finally:
            stamp("planner_out")

    def reply_ok(query, key, body):
        stamp("reply_in")
        originals["reply_ok"](query, key, body)
        stamp("reply_out")

    def lane_job(job):
        stamp("lane")
        job()

    rows: dict[str, list[float]] = {k: [] for k in STAGES + ("local", "total", "lane_start_after_send")}
    direct: list[bool] = []
    queries.PlanHandlers._dispatch_plan, pool.Dispatched.__init__ = dispatch, send
    pool.Planner._call, pool.Planner._collect, service.reply_ok = call, collect, reply_ok
    submit = gw._pools["plan"].submit
    gw._pools["plan"].submit = lambda job: submit(lambda: lane_job(job))
    try:
        for i in range(n):
            rows["local"] += time_calls(lambda _: vsgate_plan(joint_request(profile, i)), 1)
            stamps.clear()
            t0 = time.perf_counter()
            client.plan(joint_request(profile, i))
            t1 = time.perf_counter()
            marks = [t0, stamps["callback"], stamps["planner_in"], stamps["planner_out"], stamps["reply_in"],
                     stamps["reply_out"], t1]
            for name, a, b in zip(STAGES, marks, marks[1:]):
                rows[name].append(b - a)
            rows["total"].append(t1 - t0)
            rows["lane_start_after_send"].append(stamps["lane"] - stamps["planner_in"])
            direct.append("direct" in stamps)
    finally:
        queries.PlanHandlers._dispatch_plan, pool.Dispatched.__init__ = originals["dispatch"], originals["send"]
        pool.Planner._call, pool.Planner._collect, service.reply_ok = (originals["call"], originals["collect"],
                                                                       originals["reply_ok"])
        del gw._pools["plan"].submit  # the class's method again
    out = {k: float(np.median(v) * 1e3) for k, v in rows.items()}
    out["direct"] = float(np.mean(direct))
    out["planner_call_minus_local"] = out["planner_call"] - out["local"]
    out["note"] = ("client_to_callback: client encode, Zenoh, the callback up to the plan dispatch; "
                   "callback_to_planner: to the request's write to a planner process (the callback's own "
                   "write when direct, else the lane thread's wake-up too); planner_call: the worker's wake-up, "
                   "decode, planning, encode, the result back and decoded; planner_to_reply: plan store")
    return out


def alternate(client, profile, n: int) -> tuple[list[float], list[float], list[float]]:
    """The same requests planned locally (vsgate.plan in this process) and over Zenoh, alternately, so drift
    in the shared machine's load hits both: (local, remote) call times (s), and per pair the remote plan's
    compute time less the local one's, each as the planner reports it (``compute_time.total``, s)."""
    import vsgate

    local, remote, compute_gap = [], [], []
    for i in range(n):
        t0 = time.perf_counter()
        plan = vsgate.plan(joint_request(profile, i))
        t1 = time.perf_counter()
        reply = client.plan(joint_request(profile, i))
        t2 = time.perf_counter()
        local.append(t1 - t0)
        remote.append(t2 - t1)
        compute_gap.append(reply["report"]["compute_time"]["total"] - plan.report["compute_time"]["total"])
    return local, remote, compute_gap


def overhead_figures(results: dict, local: list[float], remote: list[float], compute_gap: list[float]) -> dict:
    """The remote plans' percentiles with the overhead over the local ones (median, ms) and PASS/MISS.

    ``overhead_median_ms_vs_local`` is the difference of the medians, the target's figure. The planner process
    and this one may plan at different speeds (another CPU, other threads beside it), which that difference
    counts as overhead, or hides: ``compute_gap_median_ms`` is the median of the remote plan's compute time
    less the local one's, and ``overhead_beyond_compute_median_ms`` the median per pair of the wall-time
    difference less that compute difference: the gateway's overhead alone."""
    out = percentiles(remote)
    out["local_median_ms"] = percentiles(local)["median_ms"]
    gap = np.asarray(compute_gap)
    out["compute_gap_median_ms"] = float(np.median(gap) * 1e3)
    out["overhead_beyond_compute_median_ms"] = float(np.median(np.asarray(remote) - np.asarray(local) - gap) * 1e3)
    out["ratio_median_vs_echo"] = out["median_ms"] / results["echo"]["median_ms"]
    out["echo_after_plan_median_ms"] = results["echo_after_plan"]["median_ms"]
    out["overhead_median_ms_vs_local"] = out["median_ms"] - out["local_median_ms"]
    out["overhead_target_ms"] = OVERHEAD_TARGET_MS
    out["overhead_result"] = "PASS" if out["overhead_median_ms_vs_local"] <= OVERHEAD_TARGET_MS else "MISS"
    return out


def _client_process(endpoint: str, profile_name: str, n: int, cpus, out) -> None:
    """A client in a process of its own (on ``cpus``): warm up, then :func:`alternate`; the times to ``out``."""
    import vsgate
    from vsgate.gateway.cpus import pin_this_process

    pin_this_process(cpus)
    profile = load_profile(profile_name)
    time_calls(lambda i: vsgate.plan(joint_request(profile, i)), 5)
    with Client("bench", connect=[endpoint], timeout=60) as c:
        c.wait_alive()
        time_calls(lambda i: c.plan(joint_request(profile, i)), 5)
        out.put(alternate(c, profile, n))


def client_process_figures(results: dict, endpoint: str, profile, n: int) -> dict:
    """The overhead figures with the client in a spawned process of its own, on any usable CPU."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_client_process, args=(endpoint, profile.name, n, all_cpus(), out))
    proc.start()
    try:
        local, remote, gap = out.get(timeout=600)
    finally:
        proc.join(60)
        if proc.is_alive():  # a hung client must not outlive the benchmark
            proc.kill()
            proc.join(5)
    return overhead_figures(results, local, remote, gap)


def all_cpus() -> frozenset[int]:
    """Every CPU this machine has online (this thread may be pinned to fewer)."""
    return frozenset(range(os.cpu_count() or 1))


def vsgate_plan(request: dict):
    import vsgate

    return vsgate.plan(request)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="ur10")
    parser.add_argument("--seconds", type=float, default=5.0, help="duration of each throughput/lateness phase")
    parser.add_argument("--n", type=int, default=200, help="plan requests for the latency figures")
    parser.add_argument("--plan-processes", type=int, default=2)
    parser.add_argument("--skip-streaming", action="store_true", help="skip the streamer-on-simulated-drives phase")
    parser.add_argument("--no-cpu-split", action="store_true",
                        help="run the main gateway (stages, throughput, lateness, streaming) without the CPU split too")
    args = parser.parse_args(argv)
    import vsgate

    profile = load_profile(args.profile)
    port = free_port()
    endpoint = loopback_endpoint(port)
    results: dict = {"profile": profile.name}

    # -- baseline: bare echo queryable in its own session
    echo_port = free_port()
    echo = zenoh.open(build_config(ZenohSettings(listen=(loopback_endpoint(echo_port),), loopback_only=True)))
    echo_q = echo.declare_queryable("bench/echo", lambda q: (q.reply(q.key_expr, q.payload or b""), q.drop()))
    payload = json.dumps(joint_request(profile)).encode()
    time_calls(lambda i: vsgate.plan(joint_request(profile, i)), 5)  # warm-up: profile load, imports
    with Client("bench", connect=[loopback_endpoint(echo_port)]) as c:
        def echo_call(_i):
            for r in c.session.get("bench/echo", payload=payload, timeout=10):
                assert r.ok is not None
        time_calls(echo_call, 20)
        results["echo"] = percentiles(time_calls(echo_call, max(200, args.n)))
        after_plan = []
        for i in range(args.n):
            vsgate.plan(joint_request(profile, i))
            after_plan += time_calls(echo_call, 1)
        results["echo_after_plan"] = percentiles(after_plan)
    echo_q.undeclare()
    echo.close()

    config = build_config(ZenohSettings(listen=(endpoint,), loopback_only=True))
    # the peer without the CPU split first, then the main gateway as `vsgate serve` runs it
    for main_phase, split in ((False, False), (True, not args.no_cpu_split)):
        with Gateway(config, profile, None, GatewayOptions(robot="bench", plan_processes=args.plan_processes,
                                                           plan_queue=64, plan_workers=8, cpu_split=split)) as gw:
            with Client("bench", connect=[endpoint], timeout=60) as c:
                c.wait_alive()
                # every planner process warm before timing: one still warming takes a CPU for about a second,
                # which the first figures (a few hundred ms of alternating plans) would otherwise measure
                assert gw.wait_planners_warm(120), "planner processes did not warm up"
                time_calls(lambda i: c.plan(joint_request(profile, i)), 5)
                local, remote, gap = alternate(c, profile, args.n)
            pin = gw.cpu_pin
            suffix = "" if main_phase else "_no_cpu_split"
            if main_phase:  # the main gateway's pin: its CPUs, or None without the split
                results["cpu_split"] = sorted(pin.cpus) if pin is not None else None
            results["local_plan" + suffix] = percentiles(local)
            results["gateway_plan" + suffix] = overhead_figures(results, local, remote, gap)
            if not main_phase:
                continue
            results["gateway_plan_client_process"] = client_process_figures(results, endpoint, profile, args.n)
            run_rest(results, gw, endpoint, profile, args)
    if not args.skip_streaming:
        results.update(bench_streaming(profile, args.seconds, not args.no_cpu_split))
    results["load_average_1min"] = os.getloadavg()[0]  # other processes' load at the end of the run
    print(json.dumps(results, indent=2))
    return 0


def run_rest(results: dict, gw, endpoint: str, profile, args) -> None:
    """The stages, throughput and servo-lateness figures on the running gateway ``gw``."""
    with Client("bench", connect=[endpoint], timeout=60) as c:
        results["gateway_plan_stages"] = plan_stages(gw, c, profile, args.n)
    results["throughput_1"] = run_clients(endpoint, "bench", profile, 1, args.seconds)
    results["throughput_8"] = run_clients(endpoint, "bench", profile, 8, args.seconds)
    results["throughput_8"]["ratio_vs_1_client"] = (results["throughput_8"]["plans_per_s"]
                                                    / max(1e-9, results["throughput_1"]["plans_per_s"]))
    # alternate idle and loaded phases (twice) so drift in the machine's background load hits both
    idle, busy = ServoProbe(profile.servo_period), ServoProbe(profile.servo_period)
    loads = []
    for _ in range(2):
        probe = ServoProbe(profile.servo_period)
        with probe:
            time.sleep(args.seconds / 2)
        idle.lateness += probe.lateness
        idle.realtime = probe.realtime
        probe = ServoProbe(profile.servo_period)
        with probe:
            loads.append(run_clients(endpoint, "bench", profile, 8, args.seconds / 2))
        busy.lateness += probe.lateness
        busy.realtime = probe.realtime
    results["lateness_load"] = {"clients": 8, "plans": sum(x["plans"] for x in loads),
                                "plans_per_s": sum(x["plans_per_s"] for x in loads) / len(loads)}
    results["lateness_idle"] = idle.summary()
    results["lateness_busy"] = busy.summary()
    results["lateness_busy"]["ratio_p99_vs_idle"] = (results["lateness_busy"]["p99_ms"]
                                                     / max(1e-6, results["lateness_idle"]["p99_ms"]))


def bench_streaming(profile, seconds: float, cpu_split: bool = True) -> dict:
    """The real CSP streamer on simulated drives (virtual bus, same process as the gateway): its own
    cycle-lateness statistics for one trajectory with no clients, then the same trajectory (back) while
    8 clients plan at full rate, alternating twice."""
    import secrets

    from vsgate.gateway.motion_control.loop_motion import open_drive_side

    out: dict = {}
    port = free_port()
    endpoint = loopback_endpoint(port)
    motion = open_drive_side(profile, f"virtual:bench-{secrets.token_hex(4)}", sim_drives=True)
    config = build_config(ZenohSettings(listen=(endpoint,), loopback_only=True))
    with Gateway(config, profile, motion, GatewayOptions(robot="bench", plan_processes=2, plan_queue=64,
                                                         plan_workers=8, cpu_split=cpu_split)) as gw, \
            Client("bench", connect=[endpoint], timeout=120) as c:
        c.wait_alive()
        assert c.enable()["enabled"], "the drives did not enable"  # serve's safe start: enable is explicit
        assert gw.wait_planners_warm(120), "planner processes did not warm up"
        q0 = np.asarray(c.next_state(5.0)["q"])
        q1 = np.clip(q0 + np.array([1.0, 0.3, -0.3, 0.8, 0.8, 1.0])[: profile.dof],
                     profile.position_limits[:, 0] + 0.05, profile.position_limits[:, 1] - 0.05)
        limits = {"velocity_scale": 0.5, "acceleration_scale": 0.5}
        # requests, not plan ids: under load the LRU plan store turns over within a second
        there = {"path": {"kind": "joint", "waypoints": [q0.tolist(), q1.tolist()]}, "limits": limits}
        back = {"path": {"kind": "joint", "waypoints": [q1.tolist(), q0.tolist()]}, "limits": limits}
        runs = {"idle": [], "loaded": []}
        stop_load = threading.Event()
        for phase in ("idle", "loaded", "idle", "loaded"):
            load_thread = None
            if phase == "loaded":
                stop_load.clear()
                load_thread = threading.Thread(target=_plan_until, args=(endpoint, profile, stop_load))
                load_thread.start()
                time.sleep(0.5)  # let the 8 clients get going
            try:
                for request in (there, back):
                    end = c.execute_and_wait(request=request, approach=True)
                    runs[phase].append(end["statistics"])
            finally:
                if load_thread is not None:
                    stop_load.set()
                    load_thread.join()
    for phase, stats in runs.items():
        out[f"streamer_{phase}"] = {
            "runs": len(stats), "cycles": sum(s["cycles"] for s in stats),
            "overruns": sum(s["overruns"] for s in stats),
            "lateness_p99_ms_worst_run": max(s["lateness_p99"] for s in stats) * 1e3,
            "lateness_max_ms": max(s["lateness_max"] for s in stats) * 1e3,
            "realtime": all(s["realtime"] for s in stats),
        }
    idle, loaded = out["streamer_idle"], out["streamer_loaded"]
    loaded["overrun_rate_ratio_vs_idle"] = ((loaded["overruns"] / loaded["cycles"])
                                            / max(1e-9, idle["overruns"] / idle["cycles"]))
    return out


def _plan_until(endpoint: str, profile, stop: threading.Event) -> None:
    threads = []
    for i in range(8):
        def worker(i=i):
            with Client("bench", connect=[endpoint], timeout=60) as c:
                k = i
                while not stop.is_set():
                    try:
                        c.plan(joint_request(profile, k))
                    except Exception:  # noqa: BLE001 - busy is fine here
                        pass
                    k += 8
        t = threading.Thread(target=worker)
        t.start()
        threads.append(t)
    for t in threads:
        t.join()


if __name__ == "__main__":
    raise SystemExit(main())
