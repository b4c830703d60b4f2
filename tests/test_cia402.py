"""CiA 402 master side: protocol object encodings, and boot / configuration / state machine against the
drive-side simulated drives (drivers.sim_drive) on a python-can virtual bus with the real canopen stack."""
from __future__ import annotations

import pytest

from drivers.cia402_objects import (
    GATEWAY_NODE_ID,
    RPDO1_MAPPING,
    TPDO1_MAPPING,
    Cia402State,
    ConsumerHeartbeatTime,
    FollowingErrorWindow,
    InterpolationTimePeriod,
    ProducerHeartbeatTime,
    Statusword,
    pdo_bytes,
)
from vsgate.errors import DriveError


# --------------------------------------------------------------------------- pure encodings

@pytest.mark.parametrize("sw,state", [
    (0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x0250, Cia402State.SWITCH_ON_DISABLED),
    (0x0231, Cia402State.READY_TO_SWITCH_ON),
    (0x0233, Cia402State.SWITCHED_ON),
    (0x0237, Cia402State.OPERATION_ENABLED),
    (0x1637, Cia402State.OPERATION_ENABLED),  # with target reached + CSP following bits
    (0x0217, Cia402State.QUICK_STOP_ACTIVE),
    (0x021F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x0218, Cia402State.FAULT),
    (0x0238, Cia402State.FAULT),  # fault pattern wins whatever bit 5 says
])
def test_statusword_decodes_every_state(sw, state):
    assert Statusword.state(sw) is state


def test_statusword_undefined_pattern_and_description():
    assert Statusword.state(0x0001) is None
    assert Statusword.describe(0x0218) == "fault (statusword 0x0218)"
    assert Statusword.FOLLOWING_ERROR_BIT == 0x2000 and Statusword.FAULT_BIT == 0x0008


@pytest.mark.parametrize("period,value,exponent", [(0.004, 4, -3), (0.001, 1, -3), (0.0025, 25, -4),
                                                   (0.01, 10, -3), (0.2, 200, -3), (1.0, 100, -2)])
def test_interpolation_time_period_encoding(period, value, exponent):
    itp = InterpolationTimePeriod.from_seconds(period)
    assert (itp.value, itp.exponent) == (value, exponent)
    assert itp.seconds == pytest.approx(period)


def test_interpolation_time_period_unrepresentable_is_an_error():
    with pytest.raises(DriveError, match="0x60C2"):
        InterpolationTimePeriod.from_seconds(1e-7)


def test_heartbeat_and_window_encodings():
    assert ProducerHeartbeatTime.encode(0.1) == 100
    # 0x1016: node 127 in bits 16-23, 500 ms in bits 0-15
    assert ConsumerHeartbeatTime.encode(GATEWAY_NODE_ID, 0.5) == 0x007F01F4
    with pytest.raises(DriveError, match="0x1017"):
        ProducerHeartbeatTime.encode(100.0)
    assert FollowingErrorWindow.encode(0.1, -1000.0) == 100  # direction -1: window is a magnitude


def test_pdo_layout_is_6_bytes_each():
    assert [e.mapping_value for e in RPDO1_MAPPING] == [0x60400010, 0x607A0020]
    assert [e.mapping_value for e in TPDO1_MAPPING] == [0x60410010, 0x60640020]
    assert pdo_bytes(RPDO1_MAPPING) == pdo_bytes(TPDO1_MAPPING) == 6
