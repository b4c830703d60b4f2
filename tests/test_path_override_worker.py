"""The re-timing process answers speed-up parts as the gateway's stop table asks for them (over its pipe, the
profile sent once): the same parts, prepared the same way, as computed in this process
(tests/test_path_override_speedup.py has the lock-step override cases)."""
from __future__ import annotations

import numpy as np

import vsgate
from vsgate.gateway.motion_control.retime_worker import LocalRetimers, RetimeWorker
from vsgate.gateway.motion_control.stop_table import UP_HORIZON, ladder
from vsgate.planner.planning import cached_profile
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import load_profile
from vsgate.streaming.checks import to_counts


def test_the_retiming_process_answers_the_speed_up_parts_computed_here():
    profile = load_profile("ur10")
    home = cached_profile("ur10").home
    request = {"profile": "ur10", "grid": 200, "override": 0.2,
               "path": {"kind": "joint", "waypoints": [list(map(float, home)),
                                                       list(map(float, home + np.array([0.8, -0.4, 0.5, 0.6, -0.5, 0.7])))]},
               "limits": {"velocity_scale": 0.5, "acceleration_scale": 0.5}}
    samples = vsgate.plan(request).sample(profile.servo_period)
    anchors = [0, 30, 300, 303, samples.n_samples - 1]
    heads = SampledTrajectory(period=samples.period, **{k: getattr(samples, k)[anchors]
                                                        for k in ("q", "qd", "qdd", "tau", "s", "sd", "sdd")})
    held = to_counts(samples, profile)[anchors]
    factors = ladder(0.2)
    local = LocalRetimers()
    local.load("leg", request)
    here = local.speedups("leg", heads, held, profile, factors, UP_HORIZON)
    worker = RetimeWorker(profile="ur10")
    try:
        assert worker.load("leg", request) == local.load("leg", request)
        there = worker.speedups("leg", heads, held, profile, factors, UP_HORIZON)
    finally:
        worker.close()
    assert len(there) == len(factors)
    for a, b in zip(here, there):
        assert isinstance(a[0], str) and isinstance(a[-1], str)  # at rest at the path's ends: none
        for x, y in zip(a[1:-1], b[1:-1]):
            rest, counts, payloads, s_stop = y
            assert np.array_equal(x[1], counts) and x[2] == payloads and x[3] == s_stop
            assert rest.sd[-1] == 0.0 and counts.shape[0] == rest.n_samples
