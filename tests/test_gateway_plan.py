"""Planning over Zenoh equals planning locally: same numbers, same errors."""
from __future__ import annotations

import numpy as np
import pytest

import vsgate
from vsgate.errors import VsgateError
from vsgate.gateway.client import Client, GatewayError
from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

UR10_A = [0.0, -1.57, 1.57, 0.0, 0.0, 0.0]
UR10_B = [0.5, -1.2, 1.2, 0.3, 0.3, 0.3]
UR10_C = [0.9, -1.0, 0.8, 0.6, -0.2, 0.5]


def joint_request(*waypoints, grid=300, **extra):
    return {"profile": "ur10", "path": {"kind": "joint", "waypoints": [list(w) for w in waypoints]},
            "grid": grid, **extra}


@pytest.fixture(scope="module")
def gateway_and_port():
    """One gateway for the module, planning in a spawned worker process (the production setting)."""
    port = free_port()
    gw = Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)),
                 load_profile("ur10"), None, GatewayOptions(robot="ur10", plan_processes=1))
    gw.start()
    yield gw, port
    gw.close()


@pytest.fixture
def client(gateway_and_port):
    _, port = gateway_and_port
    with Client("ur10", connect=[loopback_endpoint(port)], timeout=60) as c:
        c.wait_alive()
        yield c


def test_plan_round_trip_equals_local_plan(client, gateway_and_port):
    request = joint_request(UR10_A, UR10_B, UR10_C, limits={"velocity_scale": 0.8})
    local = vsgate.plan(request)
    reply = client.plan(request, return_samples=True)
    assert reply["plan_id"].startswith("plan-")
    assert reply["duration"] == pytest.approx(local.duration, abs=1e-12)
    remote_summary = {k: v for k, v in reply["summary"].items() if k != "compute_time"}
    local_summary = {k: v for k, v in local.summary().items() if k != "compute_time"}
    assert remote_summary == pytest.approx(local_summary)
    samples = local.sample()
    for key in ("t", "q", "qd", "qdd", "tau"):
        np.testing.assert_allclose(np.asarray(reply["samples"][key]), getattr(samples, key), rtol=0, atol=1e-12)
    assert reply["samples"]["period"] == samples.period
    gw, _ = gateway_and_port
    assert reply["plan_id"] in gw.plans


def test_plan_without_samples_is_small_and_profile_defaults_to_the_gateways(client):
    request = joint_request(UR10_A, UR10_B)
    del request["profile"]
    reply = client.plan(request)
    assert "samples" not in reply
    assert reply["duration"] == pytest.approx(vsgate.plan({**request, "profile": "ur10"}).duration, abs=1e-12)


@pytest.mark.parametrize("request_body", [
    joint_request(UR10_A, [0.0, -1.57, 1.57, 0.0, 0.0, 99.0]),   # outside a joint limit
    joint_request(UR10_A, UR10_A),                                # duplicate waypoint
    joint_request(UR10_A, UR10_B, grid=1),                        # grid out of range
    {"profile": "ur10", "path": {"kind": "spiral"}},              # unknown path kind
    joint_request(UR10_A, UR10_B, limits={"velocity_scale": 0}),  # bad scale
    {"profile": "ur10", "path": {"kind": "line", "start": [5, 5, 5], "end": [6, 6, 6]}},  # unreachable
])
def test_plan_errors_are_the_local_planners_errors(client, request_body):
    with pytest.raises(VsgateError) as local:
        vsgate.plan(request_body)
    with pytest.raises(GatewayError) as remote:
        client.plan(request_body)
    assert remote.value.code == local.value.code
    assert str(remote.value) == str(local.value)
    assert client.alive()  # and the gateway keeps serving


def test_unknown_request_fields_are_refused_by_name(client):
    with pytest.raises(GatewayError, match="bogus") as info:
        client.plan({**joint_request(UR10_A, UR10_B), "bogus": 1})
    assert info.value.code == "bad_request"
