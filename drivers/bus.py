"""CAN bus factory: one place that turns a bus selection into a python-can bus.

Everything above this module (drivers, servo loop, simulated drives) takes a
``can.BusABC`` and never asks which kind it is.

Bus selections, as ``--can INTERFACE:CHANNEL`` strings or a profile's
:class:`vsgate.profile.BusConfig`:

``virtual:NAME``
    python-can's in-process virtual bus. All virtual buses with the same NAME
    in one process see each other's frames; a bus does not receive its own
    frames unless opened with ``receive_own_messages=True``. Default for tests
    and the demo.
``remote:ws://127.0.0.1:PORT``
    a python-can-remote client (interface ``remote``) talking to a server that
    serves one backend bus to several processes. Start one with
    :class:`RemoteBusServer` (it always binds 127.0.0.1). Only loopback hosts
    are accepted: python-can-remote is unauthenticated, unencrypted
    websocket, and nothing should be able to move an arm from the network.
``socketcan:can0`` / ``socketcan:vcan0``
    Linux SocketCAN (a real adapter or a ``vcan`` test interface). The bit
    rate of a SocketCAN interface is set by the OS (``ip link set can0 type can
    bitrate 1000000``), not here. Not available on every host.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlsplit

import can

from vsgate.errors import DriveError, RequestError
from vsgate.profile import BusConfig

#: interfaces this factory knows how to open
SUPPORTED_INTERFACES = ("virtual", "remote", "socketcan")

#: hosts a ``remote:`` URL may name
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def parse_can_spec(spec: str, bitrate: int = 1_000_000) -> BusConfig:
    """Parse ``INTERFACE:CHANNEL`` (e.g. ``virtual:arm1``, ``remote:ws://127.0.0.1:54701``).

    Raises :class:`RequestError` naming the bad part of the string.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise RequestError(
            f"CAN bus {spec!r}: expected INTERFACE:CHANNEL with INTERFACE one of "
            f"{', '.join(SUPPORTED_INTERFACES)} (e.g. virtual:vsgate, remote:ws://127.0.0.1:54701, socketcan:can0)"
        )
    interface, channel = spec.split(":", 1)
    interface = interface.strip().lower()
    channel = channel.strip()
    config = BusConfig(interface=interface, channel=channel, bitrate=bitrate)
    validate_bus_config(config, where=f"CAN bus {spec!r}")
    return config


def validate_bus_config(config: BusConfig, where: str = "CAN bus") -> None:
    """Check interface, channel and bit rate; raise :class:`RequestError` naming the bad part."""
    if config.interface not in SUPPORTED_INTERFACES:
        raise RequestError(
            f"{where}: interface {config.interface!r} not supported (use one of {', '.join(SUPPORTED_INTERFACES)})"
        )
    if not config.channel:
        raise RequestError(f"{where}: channel is empty (e.g. {_EXAMPLES[config.interface]})")
    if isinstance(config.bitrate, bool) or not isinstance(config.bitrate, int) or not 10_000 <= config.bitrate <= 1_000_000:
        raise RequestError(f"{where}: bitrate {config.bitrate!r} must be an integer in [10000, 1000000] bit/s")
    if config.interface == "remote":
        _check_remote_url(config.channel, where)
    elif config.interface == "socketcan":
        if any(c.isspace() or c in "/:" for c in config.channel) or len(config.channel) > 15:
            raise RequestError(f"{where}: channel {config.channel!r} is not a network interface name like can0 or vcan0")


_EXAMPLES = {
    "virtual": "virtual:vsgate",
    "remote": "remote:ws://127.0.0.1:54701",
    "socketcan": "socketcan:can0",
}


def _check_remote_url(url: str, where: str) -> None:
    parts = urlsplit(url)
    if parts.scheme != "ws":
        raise RequestError(f"{where}: remote URL scheme {parts.scheme!r} must be 'ws' (e.g. ws://127.0.0.1:54701)")
    try:
        port = parts.port
    except ValueError:
        bad = parts.netloc.rsplit(":", 1)[-1]
        raise RequestError(f"{where}: remote URL port {bad!r} is not a port number in [1, 65535]") from None
    if parts.hostname not in LOOPBACK_HOSTS:
        raise RequestError(
            f"{where}: remote URL host {parts.hostname!r} is not loopback; python-can-remote is unauthenticated, "
            f"so only {', '.join(LOOPBACK_HOSTS)} are allowed"
        )
    if port is None:
        raise RequestError(f"{where}: remote URL has no port (e.g. ws://127.0.0.1:54701)")


def format_can_spec(config: BusConfig) -> str:
    """The ``INTERFACE:CHANNEL`` string for a bus config (inverse of :func:`parse_can_spec`)."""
    return f"{config.interface}:{config.channel}"


def open_bus(selection: BusConfig | str, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the python-can bus for a :class:`BusConfig` or an ``INTERFACE:CHANNEL`` string.

    ``receive_own_messages`` is passed to the backend (virtual and remote honour
    it; it is meant for bus monitors). Raises :class:`RequestError` for a bad
    selection and :class:`DriveError` when the bus cannot be opened.
    """
    config = parse_can_spec(selection) if isinstance(selection, str) else selection
    validate_bus_config(config, where=f"CAN bus {format_can_spec(config)!r}")
    kwargs: dict = {"interface": config.interface, "channel": config.channel}
    if config.interface in ("virtual", "remote"):
        kwargs["receive_own_messages"] = receive_own_messages
    if config.interface == "remote":
        kwargs["bitrate"] = config.bitrate
    try:
        return can.Bus(**kwargs)
    except Exception as exc:  # python-can raises CanError, OSError, RemoteError, ...
        raise DriveError(f"cannot open CAN bus {format_can_spec(config)}: {type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------- remote server

def free_loopback_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RemoteBusServer:
    """A python-can-remote server, as a child process, bound to 127.0.0.1 only.

    It serves one python-can backend bus (default: ``virtual`` with channel
    ``channel``) to every client that connects to :attr:`url`; each client sees
    the frames of all other clients. Use as a context manager or call
    :meth:`start` / :meth:`stop`. The child runs
    ``python -m can_remote -i virtual -c CHANNEL -H 127.0.0.1 -p PORT``.
    """

    def __init__(self, channel: str = "vsgate", port: int = 0, interface: str = "virtual",
                 startup_timeout: float = 15.0):
        if interface not in ("virtual",):
            raise RequestError(f"remote bus server: backend interface {interface!r} not supported here (use virtual)")
        if not channel:
            raise RequestError("remote bus server: channel is empty")
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise RequestError(f"remote bus server: port {port!r} must be in [0, 65535] (0 = pick a free one)")
        self.channel = channel
        self.interface = interface
        self.port = port or free_loopback_port()
        self.startup_timeout = startup_timeout
        self.process: subprocess.Popen | None = None
        self._log_path: Path | None = None

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def spec(self) -> str:
        """The ``--can`` string clients use."""
        return f"remote:{self.url}"

    def start(self) -> "RemoteBusServer":
        if self.process is not None:
            return self
        fd, log = tempfile.mkstemp(prefix="vsgate-can-remote-", suffix=".log")
        self._log_path = Path(log)
        cmd = [sys.executable, "-m", "can_remote", "-i", self.interface, "-c", self.channel,
               "-H", "127.0.0.1", "-p", str(self.port)]
        with os.fdopen(fd, "wb") as log_file:
            self.process = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file)
        deadline = time.monotonic() + self.startup_timeout
        while True:
            if self.process.poll() is not None:
                tail = self.log_tail()
                self.process = None
                raise DriveError(f"python-can-remote server on {self.url} exited at startup: {tail}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return self
            except OSError:
                if time.monotonic() > deadline:
                    self.stop()
                    raise DriveError(f"python-can-remote server on {self.url} did not accept connections "
                                     f"within {self.startup_timeout} s")
                time.sleep(0.05)

    def log_tail(self, n: int = 2000) -> str:
        if self._log_path is None or not self._log_path.exists():
            return ""
        return self._log_path.read_text(errors="replace")[-n:].strip()

    def stop(self) -> None:
        proc, self.process = self.process, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if self._log_path is not None:
            self._log_path.unlink(missing_ok=True)
            self._log_path = None

    def __enter__(self) -> "RemoteBusServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
