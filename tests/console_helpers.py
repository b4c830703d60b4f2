"""Helpers of the console tests: a console application over a real gateway (simulated drives, loopback Zenoh),
served by uvicorn in a thread on a free loopback port, and a CAN sniffer of the RPDO1 targets."""
from __future__ import annotations

import contextlib
import json
import struct
import threading
import time
from pathlib import Path

import can
import numpy as np

from vsgate.console.app import ConsoleOptions, build_app
from vsgate.console.bridge import Bridge
from vsgate.console.profiles import ProfileBook
from vsgate.console.server import bind
from vsgate.gateway.config import ZenohSettings, build_config

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "zenoh"


def gateway_endpoint(gw) -> str:
    return json.loads(gw._zenoh_config.get_json("listen/endpoints"))[0]


def console_config(endpoint: str, account: str | None = None):
    """A client-mode Zenoh config to ``endpoint``: plain, or with the credentials of examples/zenoh's
    ``client-<account>.json5``."""
    if account is None:
        return build_config(ZenohSettings(mode="client", connect=(endpoint,), loopback_only=True))
    return build_config(ZenohSettings(config_file=str(EXAMPLES / f"client-{account}.json5"), connect=(endpoint,),
                                      loopback_only=True))


@contextlib.contextmanager
def console_app(endpoint: str, account: str | None = None, robot: str | None = "ur10", **options):
    """(app, bridge) of a console connected to ``endpoint``; waits for ``robot`` to be alive with a state."""
    bridge = Bridge(console_config(endpoint, account), timeout=30.0, tool_point=ProfileBook().tool_point)
    try:
        if robot is not None:
            assert bridge.wait_robot(robot, 15.0), f"the console never saw robot {robot}"
        yield build_app(bridge, ProfileBook(), ConsoleOptions(**options)), bridge
    finally:
        bridge.close()


@contextlib.contextmanager
def served(app, token: str | None = None):
    """Serve ``app`` with uvicorn on a free 127.0.0.1 port in a thread; yields the page's URL."""
    import uvicorn

    listening = bind("127.0.0.1", 0, token)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [listening.sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 15
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "uvicorn did not start"
    try:
        yield listening.url
    finally:
        server.should_exit = True
        thread.join(10)


class TargetSniffer(can.Listener):
    """Every RPDO1 0x607A target (bytes 2..5, little-endian int32) per node, from a bus handle of its own
    (``spec`` as ``--can`` takes it: a second handle of a virtual bus, a client of a python-can-remote one)."""

    def __init__(self, spec: str, node_ids):
        from drivers.bus import open_bus

        self.bus = open_bus(spec)
        self.cob = {0x200 + n: n for n in node_ids}
        self.targets: dict[int, list[int]] = {n: [] for n in node_ids}
        self._lock = threading.Lock()
        self.notifier = can.Notifier(self.bus, [self])

    def on_message_received(self, msg: can.Message) -> None:
        node = self.cob.get(msg.arbitration_id)
        if node is not None and len(msg.data) >= 6:
            with self._lock:
                self.targets[node].append(struct.unpack_from("<i", bytes(msg.data), 2)[0])

    def mark(self) -> dict[int, int]:
        with self._lock:
            return {n: len(t) for n, t in self.targets.items()}

    def columns(self, profile, since: dict[int, int]) -> list[np.ndarray]:
        """Per joint (joint order), the targets (rad) sent since ``since``, each column as long as it is."""
        with self._lock:
            return [np.array([d.to_rad(c) for c in self.targets[d.node_id][since[d.node_id]:]]) for d in profile.drives]

    def rad(self, profile, since: dict[int, int]) -> np.ndarray:
        """(N, dof) targets (rad) sent since ``since``, joint order, cut to the shortest column."""
        with self._lock:
            cols = [np.array([d.to_rad(c) for c in self.targets[d.node_id][since[d.node_id]:]]) for d in profile.drives]
        n = min(len(c) for c in cols)
        return np.stack([c[:n] for c in cols], axis=1)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


def recorded_targets(log_path: str | Path, profile) -> np.ndarray:
    """(N, dof) 0x607A targets (rad) of the RPDO1 frames the gateway sent, from its candump recording
    (``(time) channel 2NN#DATA T`` lines; bytes 2..5 of RPDO1 little-endian int32), joint order."""
    nodes = {0x200 + d.node_id: j for j, d in enumerate(profile.drives)}
    cols: list[list[int]] = [[] for _ in profile.drives]
    for line in Path(log_path).read_text().splitlines():
        parts = line.split()
        if len(parts) < 3 or "#" not in parts[2] or (len(parts) > 3 and parts[3] != "T"):
            continue
        cob, data = parts[2].split("#", 1)
        j = nodes.get(int(cob, 16))
        if j is not None and len(data) >= 12:
            cols[j].append(struct.unpack_from("<i", bytes.fromhex(data), 2)[0])
    n = min(len(c) for c in cols)
    return np.array([[d.to_rad(c[i]) for d, c in zip(profile.drives, cols)] for i in range(n)])
