"""Gateway over real Zenoh sessions on loopback: access control, router topology, robustness of the query path.

No planner or drives needed here (a gateway without drives answers execute/stop with ``refused``);
planning and execution are covered in test_gateway_execute.py.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from vsgate.gateway.client import Client, GatewayError, GatewayUnavailable
from vsgate.gateway.config import ZenohConfigError, ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.router import RouterProcess
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "zenoh"


@pytest.fixture(scope="module")
def profile():
    return load_profile("ur10")


@pytest.fixture
def gateways(profile):
    """Factory: start a drive-less gateway; all are closed at teardown."""
    started: list[Gateway] = []

    def make(robot="ur10", settings: ZenohSettings | None = None, **options):
        port = free_port()
        settings = settings or ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)
        gw = Gateway(build_config(settings), profile, None,
                     GatewayOptions(robot=robot, plan_processes=0, **options))
        gw.start()
        started.append(gw)
        return gw, port

    yield make
    for gw in started:
        gw.close()


@pytest.fixture
def clients():
    opened: list[Client] = []

    def make(robot, *, port=None, config=None, timeout=10.0):
        c = Client(robot, config=config, connect=[loopback_endpoint(port)] if port else None, timeout=timeout)
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.close()


def client_config(name: str, port: int) -> zenoh.Config:
    return build_config(ZenohSettings(config_file=str(EXAMPLES / name), connect=(loopback_endpoint(port),),
                                      loopback_only=True))


# ---------------------------------------------------------------- access control example
def test_acl_example_lets_only_the_operator_reach_execute(gateways, clients):
    port = free_port()
    gw, _ = gateways(settings=ZenohSettings(config_file=str(EXAMPLES / "gateway-acl.json5"),
                                            listen=(loopback_endpoint(port),), loopback_only=True))
    operator = clients("ur10", config=client_config("client-operator.json5", port))
    operator.wait_alive()
    # the operator reaches execute: the gateway itself answers (here: no drives attached)
    with pytest.raises(GatewayError) as info:
        operator.execute(plan_id="plan-000000000000")
    assert info.value.code == "unknown_plan"
    with pytest.raises(GatewayError, match="no drives attached"):
        operator.stop()

    viewer = clients("ur10", config=client_config("client-viewer.json5", port), timeout=3.0)
    viewer.wait_alive()  # it may watch ...
    assert viewer.next_state(5.0)["robot"] == "ur10"
    t0 = time.monotonic()
    with pytest.raises(GatewayUnavailable):  # ... but execute and stop do not exist for it
        viewer.execute(plan_id="plan-000000000000")
    with pytest.raises(GatewayUnavailable):
        viewer.stop()
    assert time.monotonic() - t0 < 30  # sanity bound only; the queries resolve without a matching queryable

    # no credentials, or a wrong password: no session at all
    with pytest.raises(GatewayUnavailable, match="cannot open a Zenoh session"):
        clients("ur10", port=port)
    bad = client_config("client-operator.json5", port)
    bad.insert_json5("transport/auth/usrpwd/password", '"wrong"')
    with pytest.raises(GatewayUnavailable, match="cannot open a Zenoh session"):
        clients("ur10", config=bad)
    assert gw.counters["queries"] == 2  # only the operator's two queries ever reached the gateway


# ---------------------------------------------------------------- router with two gateways
def test_two_gateways_behind_a_router_reached_by_name(profile, clients):
    router_port, p1, p2 = free_port(), free_port(), free_port()
    router_ep = loopback_endpoint(router_port)
    with RouterProcess(router_ep):
        gws = [Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(p),), connect=(router_ep,),
                                                  loopback_only=True)),
                       profile, None, GatewayOptions(robot=name, plan_processes=0))
               for name, p in (("arm1", p1), ("arm2", p2))]
        try:
            for gw in gws:
                gw.start()
            for name in ("arm1", "arm2"):
                c = clients(name, port=router_port)  # client mode, connected to the router only
                c.wait_alive()
                assert c.next_state(5.0)["robot"] == name
                with pytest.raises(GatewayError) as info:
                    c.execute(plan_id="plan-000000000000")
                assert info.value.code == "unknown_plan"
                reply = c.plan({"path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 0, 0],
                                                                        [0.3, -1.4, 1.4, 0.2, 0.1, 0.0]]},
                                "grid": 100})
                gw = gws[0] if name == "arm1" else gws[1]
                assert reply["plan_id"] in gw.plans  # planned by that arm's gateway, stored there only
                other = gws[1] if name == "arm1" else gws[0]
                assert reply["plan_id"] not in other.plans
            assert gws[0].counters["queries"] == 2 and gws[1].counters["queries"] == 2
            nobody = clients("arm3", port=router_port, timeout=2.0)
            assert not nobody.alive(timeout=1.0)
            with pytest.raises(GatewayUnavailable):
                nobody.stop()
        finally:
            for gw in gws:
                gw.close()


# ---------------------------------------------------------------- robustness of the query path
def test_bad_inputs_each_get_a_named_error_and_the_gateway_keeps_serving(gateways, clients):
    gw, port = gateways(max_payload=4096)
    c = clients("ur10", port=port)
    c.wait_alive()
    cases = [
        (c.keys.plan, b"{not json", None, "bad_request", "not valid JSON"),
        (c.keys.plan, b'{"grid": NaN}', None, "bad_request", "NaN"),
        (c.keys.plan, b"\xc3\x28", None, "bad_request", "UTF-8"),
        (c.keys.plan, b"42", None, "bad_request", "JSON object"),
        (c.keys.plan, b"{}", "application/cbor", "bad_request", "encoding"),
        (c.keys.plan, b"x" * 5000, None, "too_large", "5000 bytes"),
        (c.keys.plan, b'{"profile": "paper-arm"}', None, "bad_request", "drives 'ur10'"),
        (c.keys.plan, b'{"return_samples": "yes"}', None, "bad_request", "return_samples"),
        (c.keys.execute, b"{}", None, "bad_request", "exactly one of plan_id or request"),
        (c.keys.execute, b'{"plan_id": 7}', None, "bad_request", "plan_id must be a string"),
        (c.keys.execute, b'{"plan_id": "p", "go": 1}', None, "bad_request", "unknown field"),
        (c.keys.execute, b'{"plan_id": "nope"}', None, "unknown_plan", "nope"),
    ]
    for key, payload, encoding, code, match in cases:
        with pytest.raises(GatewayError, match=match) as info:
            c.query(key, payload=payload, encoding=encoding)
        assert info.value.code == code, (payload, info.value.body)
    # no payload at all
    with pytest.raises(GatewayError, match="empty payload"):
        c.query(c.keys.plan)
    assert gw.counters["queries"] == len(cases) + 1
    assert c.alive()


def test_full_queue_answers_busy_at_once_and_every_query_is_answered(gateways, clients):
    """8 clients x 3 queries while the plan lane (1 worker, 1 slot) is full: every query gets an answer
    at once ('busy'); once the lane drains the gateway serves normally again."""
    gw, port = gateways(plan_workers=1, plan_queue=1)
    lane = gw.lanes["plan"]
    hold = threading.Event()
    running = threading.Event()
    assert lane.submit(lambda: (running.set(), hold.wait(30)))  # occupy the only worker ...
    assert running.wait(10)
    assert lane.submit(lambda: None)  # ... and the only queue slot
    cs = [clients("ur10", port=port, timeout=20) for _ in range(8)]
    cs[0].wait_alive()
    codes: list[str] = []
    lock = threading.Lock()

    def ask(c):
        try:
            c.query(c.keys.plan, payload=b"{bad")
            code = "ok"
        except GatewayError as exc:
            code = exc.code
        except GatewayUnavailable:
            code = "unanswered"
        with lock:
            codes.append(code)

    try:
        threads = [threading.Thread(target=ask, args=(c,)) for c in cs for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert codes == ["busy"] * 24  # answered while the lane was still blocked
        assert gw.counters["busy"] == 24
    finally:
        hold.set()
    deadline = time.monotonic() + 10
    while True:  # drained (the worker takes a moment to finish the two held jobs): a real answer again
        with pytest.raises(GatewayError) as info:
            cs[0].query(cs[0].keys.plan, payload=b"{bad")
        if info.value.code != "busy" or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert info.value.code == "bad_request"


def test_loopback_policy_refuses_an_all_address_gateway(profile):
    with pytest.raises(ZenohConfigError, match="not on 127.0.0.1"):
        build_config(ZenohSettings(listen=("tcp/0.0.0.0:0",), loopback_only=True))


def test_state_publisher_keeps_its_period_and_does_not_burst_after_a_stall(profile, clients):
    """Injected clock and sleep: every wait is one period; after a 0.5 s stall the loop re-anchors
    (one immediate publish) instead of publishing 25 late messages in a burst."""
    import threading as _threading

    now = [100.0]
    delays: list[float] = []
    go = _threading.Event()
    done = _threading.Event()

    def clock() -> float:
        return now[0]

    def sleep(dt: float) -> None:
        go.wait(20)  # hold the loop until the test's subscriber is matched
        delays.append(dt)
        if len(delays) == 10:
            now[0] += 0.5  # the machine stalls for 0.5 s inside this sleep
        now[0] += dt
        if len(delays) >= 20:
            done.wait(5)  # park the loop until the gateway closes
        else:
            time.sleep(0.002)

    port = free_port()
    gw = Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)), profile, None,
                 GatewayOptions(robot="ur10", plan_processes=0, state_period=0.02), clock=clock, sleep=sleep)
    gw.start()
    try:
        c = clients("ur10", port=port)
        with c.subscribe("state") as sub:
            deadline = time.monotonic() + 20
            while not gw._state_pub.matching_status and time.monotonic() < deadline:
                time.sleep(0.01)
            sub.drain()
            go.set()
            while len(delays) < 20 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.1)  # let the last published messages arrive (not a timing assertion)
            ts = [m["t"] for m in sub.drain()]
    finally:
        done.set()
        gw.close()
    assert len(delays) >= 20
    assert delays == pytest.approx([0.02] * len(delays), abs=1e-9)
    # published stamps: one period apart except one re-anchoring gap after the stall; no burst
    steps = np.diff(ts)
    assert len(ts) >= 15
    assert np.all(steps > 0.02 - 1e-9), steps
    assert np.sum(steps > 0.02 + 1e-9) == 1
