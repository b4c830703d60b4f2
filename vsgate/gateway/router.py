"""A Zenoh router in its own process, for tests and demos of several gateways.

    python -m vsgate.gateway.router --listen tcp/127.0.0.1:7446 [--config FILE]

prints ``ready <zid>`` once the router session is open and runs until SIGTERM,
SIGINT or end of stdin. :class:`RouterProcess` starts and stops one from Python.
Multicast scouting is off and, unless ``--allow-remote`` is given, only
loopback endpoints are accepted.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading

from vsgate.gateway.config import ZenohSettings, build_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="run a Zenoh router (multicast scouting off)")
    parser.add_argument("--listen", action="append", required=True, help="endpoint, e.g. tcp/127.0.0.1:7446")
    parser.add_argument("--config", help="Zenoh JSON5 config file to start from")
    parser.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    args = parser.parse_args(argv)
    import zenoh

    config = build_config(ZenohSettings(config_file=args.config, mode="router", listen=tuple(args.listen),
                                        loopback_only=not args.allow_remote))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(config)
    print(f"ready {session.info.zid()}", flush=True)

    def watch_stdin():
        try:
            sys.stdin.read()
        finally:
            stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    stop.wait()
    session.close()
    return 0


class RouterProcess:
    """Context manager: a router subprocess listening on ``endpoint`` (waits for it to be ready)."""

    def __init__(self, endpoint: str, config_file: str | None = None, startup_timeout: float = 20.0):
        self.endpoint = endpoint
        cmd = [sys.executable, "-m", "vsgate.gateway.router", "--listen", endpoint]
        if config_file:
            cmd += ["--config", config_file]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = _readline(self.proc, startup_timeout)
        if not line.startswith("ready"):
            self.close()
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise RuntimeError(f"zenoh router on {endpoint} did not start: {line!r} {err[-2000:]}")
        self.zid = line.split()[1]

    def close(self, timeout: float = 10.0) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                self.proc.wait(timeout)
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()

    def __enter__(self) -> "RouterProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return out[0].strip() if out else ""


if __name__ == "__main__":
    sys.exit(main())
