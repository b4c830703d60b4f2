"""A simulated cell beside the console (``vsgate console --sim-cell PROFILE``, what ``./dev.sh console`` runs):
``vsgate serve`` with the profile's simulated drives on a fresh in-process virtual CAN bus, listening on a
free loopback port, as its own process (so the console never shares the servo loop's process).

:meth:`SimCell.start` returns once the gateway printed its ready line; :meth:`SimCell.close` sends SIGINT (the
gateway stops the arm and closes), then SIGTERM / SIGKILL if it does not end.
"""
from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time

from vsgate.errors import VsgateError
from vsgate.gateway.config import free_port, loopback_endpoint


class SimCell:
    """One ``vsgate serve --sim-drives`` process (see the module docstring)."""

    def __init__(self, profile: str, *, sim_model: str = "twin", record_dir: str | None = None,
                 extra_args: tuple[str, ...] = (), can: str | None = None):
        self.profile = profile
        self.port = free_port()
        self.endpoint = loopback_endpoint(self.port)
        # a fresh in-process virtual bus by default; ``can`` (e.g. a python-can-remote bus, remote:ws://...)
        # puts the cell's drives and master on a bus another process can listen to
        self.bus = can or f"virtual:console-cell-{secrets.token_hex(4)}"
        self.args = [sys.executable, "-m", "vsgate.cli", "serve", "--profile", profile, "--can", self.bus,
                     "--sim-drives", "--sim-model", sim_model, "--listen", self.endpoint, *extra_args]
        if record_dir:
            self.args += ["--record-dir", str(record_dir)]
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []

    def start(self, timeout: float = 120.0) -> "SimCell":
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        ready = threading.Event()

        def pump():
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if " ready on " in line:
                    ready.set()
        threading.Thread(target=pump, name="sim-cell-output", daemon=True).start()
        deadline = time.monotonic() + timeout
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                tail = "\n".join(self.lines[-15:])
                self.close()
                raise VsgateError(f"the simulated cell (vsgate serve --profile {self.profile}) did not come up:\n{tail}")
        return self

    def close(self, timeout: float = 15.0) -> None:
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            proc.send_signal(sig)
            try:
                proc.wait(timeout)
                return
            except subprocess.TimeoutExpired:
                continue

    def __enter__(self) -> "SimCell":
        return self if self.proc is not None else self.start()  # started already: ``with SimCell(...).start(t)``

    def __exit__(self, *exc) -> None:
        self.close()
