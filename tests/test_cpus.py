"""vsgate.gateway.cpus: the gateway process on one CPU, the express planner on the others, and back on close."""
from __future__ import annotations

import os
import threading

from vsgate.gateway.client import Client
from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.cpus import CpuSplit, ProcessPin, split_cpus, usable_cpus
from vsgate.gateway.planning.planner_pool import Planner
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

REQUEST = {"path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0], [0.3, -1.4, 1.4, 0.2, 1.4, 0.2]]},
           "grid": 50}


def _masks() -> dict[int, frozenset[int]]:
    """Every thread of this process and the CPUs it may run on (a thread that exits meanwhile is left out)."""
    out = {}
    for t in os.listdir("/proc/self/task"):
        try:
            out[int(t)] = frozenset(os.sched_getaffinity(int(t)))
        except OSError:
            continue
    return out


def test_the_split_gives_the_gateway_one_cpu_the_express_worker_the_others_and_the_niced_ones_all():
    assert split_cpus(frozenset({3})) is None  # one CPU: nothing to split
    assert split_cpus(frozenset({0, 1})) == CpuSplit(gateway=frozenset({0}), express=frozenset({1}),
                                                      planners=frozenset({0, 1}))
    assert split_cpus(frozenset({7, 2, 5})) == CpuSplit(gateway=frozenset({2}), express=frozenset({5, 7}),
                                                         planners=frozenset({2, 5, 7}))


def test_a_process_pin_covers_every_thread_those_started_meanwhile_too_and_restore_gives_the_mask_back():
    before = usable_cpus()
    cpu = frozenset({min(before)})
    stop = threading.Event()
    early = threading.Thread(target=stop.wait, daemon=True)
    early.start()
    pin = ProcessPin(cpu)
    late = threading.Thread(target=stop.wait, daemon=True)
    late.start()
    try:
        assert pin.pinned
        masks = _masks()
        assert set(masks.values()) == {cpu} and early.native_id in masks and late.native_id in masks
    finally:
        pin.restore()
    try:
        masks = _masks()
        assert masks[early.native_id] == masks[late.native_id] == masks[threading.get_native_id()] == before
        pin.restore()  # idempotent
        assert _masks()[late.native_id] == before
    finally:
        stop.set()


def test_planner_workers_run_on_the_cpus_of_the_split():
    usable = sorted(usable_cpus())
    split = CpuSplit(gateway=frozenset(usable[:1]), express=frozenset(usable[-1:]), planners=frozenset(usable[:1]))
    planner = Planner(1, timeout=120, express=True, cpus=split)
    try:
        assert planner.wait_warm(120)
        by_niceness = {w.niceness: frozenset(os.sched_getaffinity(w.process.pid)) for w in planner._workers}
        assert by_niceness == {0: split.express, 10: split.planners}
        assert planner.plan({**REQUEST, "profile": "ur10"}).duration > 0
    finally:
        planner.close()


def test_a_gateway_with_the_cpu_split_pins_this_process_while_it_runs_and_plans():
    before = usable_cpus()
    split = split_cpus()
    port = free_port()
    config = build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True))
    with Gateway(config, load_profile("ur10"), None, GatewayOptions(robot="cpus", cpu_split=True)) as gw:
        if split is None:  # a machine with one CPU: nothing is pinned
            assert gw.cpu_pin is None
        else:
            assert gw.cpu_pin is not None and gw.cpu_pin.cpus == split.gateway
            assert set(_masks().values()) == {split.gateway}  # Zenoh's threads and the lanes included
            # the express worker runs, on the CPUs the gateway left it, although this thread now has one CPU
            assert gw.wait_planners_warm(120) and gw._planner.express
            placed = {w.niceness: frozenset(os.sched_getaffinity(w.process.pid)) for w in gw._planner._workers}
            assert placed == {0: split.express, 10: split.planners}
        with Client("cpus", connect=[loopback_endpoint(port)], timeout=60) as client:
            client.wait_alive()
            assert client.plan(REQUEST)["duration"] > 0
    assert set(_masks().values()) == {before}


def test_a_gateway_that_fails_to_start_leaves_this_process_as_it_was():
    import pytest

    before = _masks()
    config = build_config(ZenohSettings(listen=(loopback_endpoint(free_port()),), loopback_only=True))
    with pytest.raises(ValueError):
        Gateway(config, load_profile("ur10"), None, GatewayOptions(robot="cpus", cpu_split=True, plan_store=0,
                                                                    plan_processes=0))
    after = _masks()
    assert all(after[t] == mask for t, mask in before.items() if t in after)
