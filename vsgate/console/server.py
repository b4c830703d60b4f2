"""Running the console: the Zenoh bridge, the application on uvicorn, the access token, the start-up lines.

Bound to 127.0.0.1 by default. Bound anywhere else the console requires a token (``--token``, or one made
up at start) and says so, with the URL that carries it. The console connects to Zenoh with its own
configuration (``--zenoh-config``: its own user/password), so the gateway's access control decides what it
may do whatever the page asks.
"""
from __future__ import annotations

import ipaddress
import secrets
import socket
from dataclasses import dataclass
from typing import Callable

import zenoh

from vsgate.console.app import ConsoleOptions, build_app
from vsgate.console.bridge import Bridge
from vsgate.console.profiles import ProfileBook

LOOPBACK_NAMES = {"localhost", "localhost.localdomain"}


def is_loopback_host(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and localhost."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def required_token(host: str, token: str | None) -> str | None:
    """The token to require: the one given; beyond loopback a new one when none is given; else None."""
    if token:
        return token
    return None if is_loopback_host(host) else secrets.token_urlsafe(24)


@dataclass
class Listening:
    """Where the console listens: the socket (already bound) and the URL to open."""

    sock: socket.socket
    url: str


def bind(host: str, port: int, token: str | None) -> Listening:
    """Bind the console's TCP socket (port 0: a free one) and build the URL (with the token, if any)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host.strip("[]"), port))
    sock.listen(64)
    bound = sock.getsockname()[1]
    shown = f"[{host.strip('[]')}]" if family == socket.AF_INET6 else host
    url = f"http://{shown}:{bound}/" + (f"?token={token}" if token else "")
    return Listening(sock, url)


def announcement(host: str, options: ConsoleOptions, url: str) -> list[str]:
    """The lines the console prints at start: whether a token is required and why, then the URL to open
    (carrying the token, if any). ``options.token`` as :func:`required_token` left it."""
    lines = []
    if options.token:
        lines.append(f"vsgate console: bound to {host}, beyond loopback: every request needs the token "
                     "(header X-Console-Token, or the URL below)" if not is_loopback_host(host)
                     else "vsgate console: every request needs the token given with --token")
    lines.append(f"vsgate console: {'read-only, ' if options.read_only else ''}open {url}")
    return lines


def serve(config: zenoh.Config, host: str, port: int, options: ConsoleOptions, *,
          say: Callable[[str], None] = print, timeout: float = 30.0) -> None:
    """Run the console until interrupted (uvicorn handles SIGINT/SIGTERM)."""
    import uvicorn

    options.token = required_token(host, options.token)
    profiles = ProfileBook(options.profiles)
    bridge = Bridge(config, timeout=timeout, tool_point=profiles.tool_point)
    try:
        app = build_app(bridge, profiles, options)
        listening = bind(host, port, options.token)
        for line in announcement(host, options, listening.url):
            say(line)
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        server.run(sockets=[listening.sock])
    finally:
        bridge.close()
