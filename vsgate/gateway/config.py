"""Zenoh configuration for the gateway and its clients.

Defaults are safe for a bench: peer mode, listen on ``tcp/127.0.0.1:7447`` only,
multicast scouting OFF (gossip stays on: it only travels over links we opened,
and lets peers behind a router find each other). A JSON5 file
(``zenoh.Config.from_file``) passes through for real deployments (router mode,
TLS, user/password, access control); ``--listen``/``--connect`` override its
endpoints.

Loopback-only policy: with ``loopback_only=True`` (tests, or the environment
variable ``VSGATE_ZENOH_LOOPBACK_ONLY=1``) a configuration that would listen or
connect anywhere but 127.0.0.1/::1/localhost, or that has multicast scouting
on, is refused with :class:`ZenohConfigError`. Without it such a configuration
is allowed (a user may legitimately listen on their LAN) but reported by
:func:`exposure_warnings`.
"""
from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass
from pathlib import Path

import zenoh

from vsgate.errors import VsgateError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: largest Zenoh message accepted by configurations vsgate builds (bytes)
MAX_ZENOH_MESSAGE_BYTES = 64 << 20
LOOPBACK_ENV = "VSGATE_ZENOH_LOOPBACK_ONLY"
_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}
_ZENOH_DEFAULT_LISTEN = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"], "client": []}


class ZenohConfigError(VsgateError):
    """A Zenoh configuration is unreadable or violates the loopback-only policy."""

    code = "bad_config"
    exit_code = 8


def loopback_only_from_env() -> bool:
    """True when ``VSGATE_ZENOH_LOOPBACK_ONLY`` is set to 1/true/yes."""
    return os.environ.get(LOOPBACK_ENV, "").strip().lower() in ("1", "true", "yes")


@dataclass(frozen=True)
class ZenohSettings:
    """What the gateway or a client asks of Zenoh; turned into a ``zenoh.Config`` by :func:`build_config`.

    config_file: optional Zenoh JSON5 file passed through unchanged except for the fields below.
    mode: ``peer`` / ``client`` / ``router``; ``None`` keeps the file's (or ``peer``).
    listen / connect: endpoints such as ``tcp/127.0.0.1:7447``; ``None`` keeps the file's value
      (without a file: listen on :data:`DEFAULT_ENDPOINT` for peer/router, nothing for client).
    loopback_only: refuse non-loopback endpoints and multicast scouting (see module doc).
    """

    config_file: str | None = None
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    loopback_only: bool = False


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """Return the ``zenoh.Config`` for ``settings``; raise :class:`ZenohConfigError` naming what is wrong."""
    if settings.config_file:
        path = Path(settings.config_file)
        if not path.is_file():
            raise ZenohConfigError(f"zenoh config file not found: {path}")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"zenoh config {path}: {exc}") from None
        _resolve_relative_files(config, path.parent)
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        # zenoh's default accepts 1 GiB messages into memory; the gateway answers anything above its own
        # request limit (1 MiB) with ``too_large``, and zenoh drops what exceeds this outright
        config.insert_json5("transport/link/rx/max_message_size", str(MAX_ZENOH_MESSAGE_BYTES))
        if settings.mode != "client" and settings.listen is None:
            config.insert_json5("listen/endpoints", json.dumps([DEFAULT_ENDPOINT]))
        if settings.mode == "client" and settings.listen is None:
            config.insert_json5("listen/endpoints", "[]")
    if settings.mode is not None:
        if settings.mode not in ("peer", "client", "router"):
            raise ZenohConfigError(f"zenoh mode must be peer, client or router, got {settings.mode!r}")
        config.insert_json5("mode", json.dumps(settings.mode))
    try:
        if settings.listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"bad zenoh endpoint: {exc}") from None
    problems = exposure_warnings(config)
    if settings.loopback_only and problems:
        raise ZenohConfigError("loopback-only policy: " + "; ".join(problems))
    return config


#: file-valued settings that vsgate resolves relative to the config file's directory
RELATIVE_FILE_KEYS = ("transport/auth/usrpwd/dictionary_file",
                      "transport/link/tls/root_ca_certificate",
                      "transport/link/tls/listen_private_key",
                      "transport/link/tls/listen_certificate",
                      "transport/link/tls/connect_private_key",
                      "transport/link/tls/connect_certificate")


def _resolve_relative_files(config: zenoh.Config, base: Path) -> None:
    """Make relative file paths in ``config`` relative to ``base`` (the config file's directory)."""
    for key in RELATIVE_FILE_KEYS:
        try:
            value = json.loads(config.get_json(key))
        except (zenoh.ZError, ValueError):
            continue
        if isinstance(value, str) and value and not Path(value).is_absolute():
            resolved = (base / value).resolve()
            if not resolved.is_file():
                raise ZenohConfigError(f"{key}: file not found: {resolved}")
            config.insert_json5(key, json.dumps(str(resolved)))


def effective_mode(config: zenoh.Config) -> str:
    mode = json.loads(config.get_json("mode"))
    return mode or "peer"


def _per_mode(value, mode: str, default):
    if isinstance(value, dict):
        return value.get(mode, default.get(mode) if isinstance(default, dict) else default)
    return default if value is None else value


def effective_endpoints(config: zenoh.Config, which: str) -> list[str]:
    """The endpoints the session will listen on / connect to (``which`` = ``listen`` or ``connect``)."""
    mode = effective_mode(config)
    raw = json.loads(config.get_json(f"{which}/endpoints"))
    default = _ZENOH_DEFAULT_LISTEN if which == "listen" else []
    return list(_per_mode(raw, mode, default) or [])


def multicast_enabled(config: zenoh.Config) -> bool:
    raw = json.loads(config.get_json("scouting/multicast/enabled"))
    return True if raw is None else bool(raw)  # zenoh's default is on


def endpoint_host(endpoint: str) -> str | None:
    """Host part of ``proto/host:port[#metadata]``; ``None`` for non-IP locators (unixsock-stream, ...)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, _port = rest.rpartition(":")
    return host


def is_loopback_endpoint(endpoint: str) -> bool:
    proto = endpoint.partition("/")[0]
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    host = endpoint_host(endpoint)
    return host in _LOOPBACK_HOSTS


def exposure_warnings(config: zenoh.Config) -> list[str]:
    """Human-readable reasons why ``config`` reaches beyond this machine (empty list: loopback only)."""
    problems = []
    if multicast_enabled(config):
        problems.append("scouting/multicast/enabled is on (set it to false)")
    for which in ("listen", "connect"):
        for ep in effective_endpoints(config, which):
            if not is_loopback_endpoint(ep):
                problems.append(f"{which} endpoint {ep!r} is not on 127.0.0.1")
    return problems


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests and demos)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"
