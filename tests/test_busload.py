"""Bus-load budget: frame lengths and loads against hand computation, and the refusal of a too-fast period."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vsgate.streaming.busload import check_bus_load, csp_bus_load, profile_bus_load, worst_case_frame_bits
from vsgate.errors import SafetyError
from vsgate.profile import BusConfig, DriveMapping, Profile, StreamingConfig


def six_axis_profile(servo_period: float = 0.004, bitrate: int = 1_000_000, max_bus_load: float = 0.7) -> Profile:
    dof = 6
    return Profile(
        name="busload-test", source=Path("busload-test.yaml"), urdf_path=Path("none.urdf"), tool_frame="tool0",
        joint_names=tuple(f"j{i}" for i in range(dof)),
        position_limits=np.tile([-3.0, 3.0], (dof, 1)), velocity_limits=np.full(dof, 2.0),
        acceleration_limits=np.full(dof, 10.0), torque_limits=np.full(dof, 100.0),
        coulomb_friction=np.zeros(dof), viscous_friction=np.zeros(dof), servo_period=servo_period,
        home=np.zeros(dof), tool_orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        drives=tuple(DriveMapping(node_id=i + 1, counts_per_rev=4096) for i in range(dof)),
        bus=BusConfig(bitrate=bitrate), streaming=StreamingConfig(max_bus_load=max_bus_load),
    )


def hand_frame_bits(n: int) -> int:
    # SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15 -> 34 + 8n stuffable bits;
    # worst case one stuff bit per 4 after the first; + CRC delim 1, ACK 2, EOF 7, IFS 3.
    stuffable = 1 + 11 + 1 + 1 + 1 + 4 + 8 * n + 15
    return stuffable + (stuffable - 1) // 4 + 1 + 2 + 7 + 3


@pytest.mark.parametrize("n,expected", [(0, 55), (1, 65), (6, 115), (8, 135)])
def test_frame_length_matches_hand_computation(n, expected):
    assert worst_case_frame_bits(n) == expected == hand_frame_bits(n)


def test_extended_frames_are_longer_and_bad_sizes_refused():
    # 29-bit id: 20 more stuffable bits (SRR, IDE, 18-bit id extension, r1) -> 8n + 67 + floor((53 + 8n)/4)
    assert worst_case_frame_bits(8, extended_id=True) == 64 + 67 + (53 + 64) // 4
    with pytest.raises(ValueError):
        worst_case_frame_bits(9)


def test_six_drive_load_matches_hand_computation():
    load = csp_bus_load(n_drives=6, period=0.004, bitrate=1_000_000, heartbeat_period=0.1)
    # SYNC + six RPDO1 (6 bytes) + six TPDO1 (6 bytes) + six TPDO2 (0x60F4, 4 bytes)
    bits = 55 + 6 * 115 + 6 * 115 + 6 * 95
    assert load.bits_per_cycle == bits == 2005
    assert math.isclose(load.cyclic_load, 2005 / 4000)
    assert math.isclose(load.background_load, 7 * 65 / 100_000)  # 6 drives + gateway heartbeat, 1 byte, 100 ms
    assert math.isclose(load.load, 2005 / 4000 + 7 * 65 / 100_000)


def test_profile_servo_period_within_budget_passes():
    load = check_bus_load(six_axis_profile(servo_period=0.004))
    assert load.load < 0.7
    assert load.period == 0.004


def test_one_ms_with_six_drives_at_1_mbit_is_refused_with_the_number():
    profile = six_axis_profile()
    with pytest.raises(SafetyError) as exc:
        check_bus_load(profile, period=0.001)
    msg = str(exc.value)
    expected = 2005 / 1000 + 7 * 65 / 100_000
    assert f"{expected:.1%}" in msg  # 200.9%
    assert "70%" in msg and "1 ms" in msg


def test_two_ms_is_just_over_the_limit_and_shortest_period_is_reported():
    # 2005 bit / 2 ms = 100.25 % > 70 %: refused; the message names the shortest admissible period
    with pytest.raises(SafetyError) as exc:
        check_bus_load(six_axis_profile(), period=0.002)
    shortest = 2005 / (1e6 * (0.7 - 7 * 65 / 100_000))
    assert f"{shortest * 1e3:.3f} ms" in str(exc.value)
    # and that period itself passes (just), a hair shorter does not
    check_bus_load(six_axis_profile(), period=shortest * 1.0001)
    with pytest.raises(SafetyError):
        check_bus_load(six_axis_profile(), period=shortest * 0.999)


def test_lower_bitrate_scales_the_load():
    fast = profile_bus_load(six_axis_profile(bitrate=1_000_000))
    slow = profile_bus_load(six_axis_profile(bitrate=500_000))
    assert math.isclose(slow.load, 2 * fast.load)
    with pytest.raises(SafetyError):
        check_bus_load(six_axis_profile(bitrate=250_000))  # 4 ms at 250 kbit/s: 143.5 % + heartbeats
