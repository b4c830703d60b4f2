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


def test_many_clients_plan_at_once_and_each_gets_its_own_plan(gateway_and_port):
    import threading

    _, port = gateway_and_port
    targets = [[0.1 * (k + 1), -1.3, 1.3, 0.2, 0.1, 0.0] for k in range(8)]
    replies: dict[int, dict] = {}
    errors: list[BaseException] = []

    def one(k):
        try:
            with Client("ur10", connect=[loopback_endpoint(port)], timeout=60) as c:
                replies[k] = c.plan(joint_request(UR10_A, targets[k], grid=200))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    assert len({r["plan_id"] for r in replies.values()}) == 8
    for k, reply in replies.items():
        assert reply["duration"] == pytest.approx(vsgate.plan(joint_request(UR10_A, targets[k], grid=200)).duration,
                                                  abs=1e-12)


def test_plans_are_kept_in_a_bounded_lru_store():
    port = free_port()
    with Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)),
                 load_profile("ur10"), None, GatewayOptions(robot="ur10", plan_processes=0, plan_store=2)) as gw, \
            Client("ur10", connect=[loopback_endpoint(port)], timeout=60) as c:
        c.wait_alive()
        ids = [c.plan(joint_request(UR10_A, t, grid=100))["plan_id"] for t in (UR10_B, UR10_C)]
        assert gw.plans.get(ids[0]) is not None  # touch the first: the second becomes least recent
        ids.append(c.plan(joint_request(UR10_B, UR10_C, grid=100))["plan_id"])
        assert len(gw.plans) == 2 and ids[1] not in gw.plans and ids[0] in gw.plans
        with pytest.raises(GatewayError, match="evicted") as info:
            c.execute(plan_id=ids[1])
        assert info.value.code == "unknown_plan"


def _local_error(payload: bytes, encoding: str | None) -> VsgateError:
    """What the gateway's own checks, then the planner, say about a plan body, in this process."""
    from vsgate.gateway.planning.plan_wire import parse_plan_payload

    with pytest.raises(VsgateError) as info:
        request, _ = parse_plan_payload(payload, encoding, "ur10")
        vsgate.plan(request)
    return info.value


BAD_BODIES = [
    (b"{not json", None, "not valid JSON"),
    (b'{"grid": NaN}', None, "NaN"),
    (b"\xc3\x28", None, "UTF-8"),
    (b"42", None, "JSON object"),
    (b"{}", "application/cbor", "encoding"),
    (b'{"profile": "paper-arm"}', None, "drives 'ur10'"),
    (b'{"return_samples": "yes"}', None, "return_samples"),
    (b'{"path": {"kind": "joint", "waypoints": [[0, 0, 0, 0, 0, 0]]}}', None, "waypoints"),
    (b'{"path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 0, 0], [0.5, -1.2, 1.2, 0.3, 0.3, 0.3]]}, '
     b'"grid": "many"}', None, "grid"),
]


@pytest.mark.parametrize("pad", [0, 40_000], ids=["straight-to-a-worker", "through-the-lane"])
def test_a_bad_plan_body_parsed_in_the_planner_process_gets_the_gateways_error_naming_the_field(
        client, gateway_and_port, pad):
    """The planner process decodes and checks a plan body with the gateway's functions: the same code and
    message as those checks in-process, whichever way the query went (a payload over the direct limit
    goes through the lane thread)."""
    gw, _ = gateway_and_port
    assert gw.wait_planners_warm(120)
    for payload, encoding, match in BAD_BODIES:
        body = payload + b" " * pad
        local = _local_error(body, encoding)
        with pytest.raises(GatewayError, match=match) as remote:
            client.query(client.keys.plan, payload=body, encoding=encoding)
        assert (remote.value.code, str(remote.value)) == (local.code, str(local)), body[:80]
    with pytest.raises(GatewayError, match="empty payload"):
        client.query(client.keys.plan)
    assert client.alive()


def test_an_idle_worker_gets_the_query_from_the_callback_and_the_plan_is_kept_for_execute(client, gateway_and_port):
    """An idle, warm worker takes a plan query straight from the Zenoh callback; one over the direct limit
    goes through the lane; both plans are the same, and the stored request is the checked request (the
    gateway's profile set, the gateway-only field taken out), decoded when first asked for."""
    import json

    from vsgate.gateway.planning.planner_pool import DISPATCH_MAX_BYTES

    gw, _ = gateway_and_port
    assert gw.wait_planners_warm(120)
    dispatched = []
    original = gw._planner.dispatch
    gw._planner.dispatch = lambda *args: dispatched.append(original(*args)) or dispatched[-1]
    try:
        request = joint_request(UR10_A, UR10_B)
        del request["profile"]
        body = json.dumps({**request, "return_samples": False}).encode()
        direct = client.query(client.keys.plan, payload=body)
        assert len(dispatched) == 1 and dispatched[0] is not None
        padded = body + b" " * (DISPATCH_MAX_BYTES + 1)
        through_lane = client.query(client.keys.plan, payload=padded)
        assert len(dispatched) == 1  # too large to copy in the callback: not offered to a worker there
    finally:
        del gw._planner.dispatch
    assert direct["duration"] == through_lane["duration"] > 0
    for reply in (direct, through_lane):
        record = gw.plans.get(reply["plan_id"])
        assert record.request == {**request, "profile": "ur10"}
        assert record.result.servo_samples is not None
