"""Issue #18 item 6, the safe start: the gateway boots and configures the drives and leaves them not enabled;
``enable`` is the client's explicit request; ``open_drive_side(enable=True)`` (serve ``--enable-at-start``)
enables at start. Real stack: simulated drives on a python-can virtual bus, real canopen master, Zenoh on
loopback."""
from __future__ import annotations

import secrets

import numpy as np
import pytest

from drivers.cia402_objects import Cia402State
from gateway_helpers import joint_request, profile, wait_end  # noqa: F401 - fixtures
from vsgate.gateway.client import GatewayError
from vsgate.gateway.motion_control.loop_motion import NOT_ENABLED, open_drive_side


def enabled_ever(arm) -> list[int]:
    """Simulated drives that ever entered operation enabled."""
    return [d.node_id for d in arm.drives if any(t.target is Cia402State.OPERATION_ENABLED for t in d.transitions)]


def test_the_gateway_starts_with_its_drives_configured_not_enabled_until_enable(profile, make_gateway_rig):
    with make_gateway_rig(profile, enable=False) as (gw, client, motion):
        state = client.next_state(5.0)
        assert state["enabled"] is False and state["loop"] == "stopped"
        # not enabled, and said so; on a stalled host the idle drives' feedback may have been late once (a
        # feedback_lost fault while stopped: the state then says fault, and enable resets it)
        if state["fault"] is None:
            assert state["status"] == "not_enabled" and state["status_message"] == NOT_ENABLED
        else:
            assert state["status"] == "fault" and state["cause"]["kind"] == "feedback_lost", state["cause"]
        assert {d["state"] for d in state["drives"]} <= {"switch_on_disabled", "no_answer"}
        # configured: every drive answers on TPDO1 (NMT operational, PDO mapped), none enabled
        assert state["q"] is not None and len(state["q"]) == profile.dof
        assert all(d.nmt_state == "OPERATIONAL" for d in motion.sim_arm.drives)
        assert enabled_ever(motion.sim_arm) == []

        q0 = np.asarray(state["q"])
        request = joint_request(q0, q0 + 0.1)
        with pytest.raises(GatewayError) as refused:
            client.execute(request=request)
        assert refused.value.code == "refused" and "send enable" in str(refused.value)
        assert enabled_ever(motion.sim_arm) == []  # a refused execute touched no drive

        with client.subscribe("events") as events:
            reply = client.enable()
            assert reply["enabled"] is True
            assert {d["state"] for d in reply["drives"]} == {"operation_enabled"}
            after = client.next_state(5.0)
            assert after["status"] == "enabled" and after["enabled"] is True
            accepted = client.execute(request=request)
            assert wait_end(events, accepted["execution_id"])["event"] == "finished"


def test_open_drive_side_enables_at_start_only_when_asked(profile):
    motion = open_drive_side(profile, f"virtual:safe-start-{secrets.token_hex(4)}", sim_drives=True, enable=True)
    try:
        snap = motion.snapshot()
        assert snap.enabled and snap.extra["status"] == "enabled"
        assert sorted(enabled_ever(motion.sim_arm)) == sorted(d.node_id for d in profile.drives)
    finally:
        motion.close()
