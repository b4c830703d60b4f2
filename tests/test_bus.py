"""CAN bus factory (drivers.bus): parsing, virtual buses, the loopback python-can-remote server."""
from __future__ import annotations

import shutil
import subprocess
import uuid

import can
import pytest

from drivers.bus import RemoteBusServer, format_can_spec, open_bus, parse_can_spec, validate_bus_config
from vsgate.errors import DriveError, RequestError
from vsgate.profile import BusConfig, load_profile


def frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


@pytest.mark.parametrize("spec,expected", [
    ("virtual:arm1", BusConfig("virtual", "arm1")),
    ("VIRTUAL: arm1 ", BusConfig("virtual", "arm1")),
    ("remote:ws://127.0.0.1:54701", BusConfig("remote", "ws://127.0.0.1:54701")),
    ("remote:ws://localhost:1", BusConfig("remote", "ws://localhost:1")),
    ("socketcan:can0", BusConfig("socketcan", "can0")),
    ("socketcan:vcan0", BusConfig("socketcan", "vcan0")),
])
def test_parse_can_spec(spec, expected):
    config = parse_can_spec(spec)
    assert config == expected
    assert parse_can_spec(format_can_spec(config)) == config


@pytest.mark.parametrize("spec,named", [
    ("virtual", "INTERFACE:CHANNEL"),
    ("", "INTERFACE:CHANNEL"),
    ("pcan:PCAN_USBBUS1", "interface 'pcan'"),
    ("virtual:", "channel is empty"),
    ("remote:127.0.0.1:54701", "scheme"),
    ("remote:wss://127.0.0.1:54701", "scheme 'wss'"),
    ("remote:ws://192.168.1.20:54701", "host '192.168.1.20' is not loopback"),
    ("remote:ws://0.0.0.0:54701", "host '0.0.0.0' is not loopback"),
    ("remote:ws://127.0.0.1", "no port"),
    ("remote:ws://127.0.0.1:http", "port 'http'"),
    ("remote:ws://127.0.0.1:70000", "port '70000'"),
    ("socketcan:can 0", "'can 0'"),
    ("socketcan:/dev/can0", "'/dev/can0'"),
])
def test_parse_errors_name_the_bad_part(spec, named):
    with pytest.raises(RequestError, match=None) as exc:
        parse_can_spec(spec)
    assert named in str(exc.value)


def test_bitrate_is_checked():
    with pytest.raises(RequestError, match="bitrate"):
        validate_bus_config(BusConfig("virtual", "x", bitrate=5))
    assert parse_can_spec("virtual:x", bitrate=500_000).bitrate == 500_000


def test_profile_bus_config_opens():
    profile = load_profile("ur10")
    validate_bus_config(profile.bus)
    bus = open_bus(BusConfig(profile.bus.interface, f"profile-{uuid.uuid4().hex[:8]}", profile.bus.bitrate))
    bus.shutdown()


def test_virtual_buses_with_the_same_name_see_each_other_only():
    name = f"bus-{uuid.uuid4().hex[:8]}"
    a, b, other = open_bus(f"virtual:{name}"), open_bus(f"virtual:{name}"), open_bus(f"virtual:{name}-x")
    try:
        a.send(frame(0x123, b"\x01\x02"))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
        a.send(frame(0x124, b""))  # ordering: once 0x124 is at b, nothing else is pending
        assert b.recv(5.0).arbitration_id == 0x124
        assert a.recv(0) is None  # no own frames by default
        assert other.recv(0) is None
    finally:
        for bus in (a, b, other):
            bus.shutdown()


def test_receive_own_messages_is_passed_through():
    bus = open_bus(f"virtual:own-{uuid.uuid4().hex[:8]}", receive_own_messages=True)
    try:
        bus.send(frame(0x55, b"\xaa"))
        assert bus.recv(5.0).arbitration_id == 0x55
    finally:
        bus.shutdown()


def test_socketcan_is_not_faked():
    """No SocketCAN here: opening it fails with a DriveError naming the bus (never a fake bus)."""
    try:
        bus = open_bus("socketcan:vcan-vsgate9")
    except DriveError as exc:
        assert "socketcan:vcan-vsgate9" in str(exc)
    else:  # a host with this interface: it is a real SocketCAN bus
        assert type(bus).__name__ == "SocketcanBus"
        bus.shutdown()


def test_remote_server_refused_when_nothing_listens():
    with RemoteBusServer("unused") as server:
        port = server.port
    with pytest.raises(DriveError, match=f"remote:ws://127.0.0.1:{port}"):
        open_bus(f"remote:ws://127.0.0.1:{port}")


def test_remote_server_binds_loopback_and_relays_between_clients():
    with RemoteBusServer(f"srv-{uuid.uuid4().hex[:8]}") as server:
        assert server.url.startswith("ws://127.0.0.1:")
        assert "-H" in server.process.args and server.process.args[server.process.args.index("-H") + 1] == "127.0.0.1"
        if shutil.which("ss"):  # the listening socket's local address is 127.0.0.1, never 0.0.0.0 / *
            listening = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout.splitlines()
            local = [line.split()[3] for line in listening[1:] if line.split()[3].endswith(f":{server.port}")]
            assert local == [f"127.0.0.1:{server.port}"], local
        a, b = open_bus(server.spec), open_bus(server.spec)
        try:
            for i in range(20):
                a.send(frame(0x180 + (i % 4), bytes([i])))
            got = [b.recv(5.0) for _ in range(20)]
            assert [bytes(m.data)[0] for m in got] == list(range(20))  # in order, none lost
            b.send(frame(0x77F, b"\x05"))
            assert a.recv(5.0).arbitration_id == 0x77F
        finally:
            a.shutdown()
            b.shutdown()
    assert server.process is None


def test_remote_server_argument_errors():
    with pytest.raises(RequestError, match="port"):
        RemoteBusServer("x", port=70000)
    with pytest.raises(RequestError, match="channel"):
        RemoteBusServer("")
