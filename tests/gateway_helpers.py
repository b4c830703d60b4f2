"""Helpers of the gateway tests that drive simulated drives through a real Zenoh session (see tests/conftest.py
for the gateway rig): waiting for state and events, joint-space requests, what the drives latched."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from vsgate.profile import load_profile

END_KINDS = ("finished", "stopped", "fault")


# the fixtures of the ur10 gateway tests (imported by name into their modules)
@pytest.fixture(scope="module")
def profile():
    return load_profile("ur10")


@pytest.fixture
def rig(profile, make_gateway_rig):
    """(gateway, client, motion) of a ur10 gateway on simulated drives (tests/conftest.py)."""
    with make_gateway_rig(profile) as r:
        yield r


def actual_q(client) -> np.ndarray:
    return np.asarray(client.next_state(5.0)["q"])


def settled_q(client, timeout: float = 5.0) -> np.ndarray:
    """The feedback once two state messages in a row agree (the arm at rest)."""
    deadline = time.monotonic() + timeout
    last = actual_q(client)
    while time.monotonic() < deadline:
        time.sleep(0.05)
        q = actual_q(client)
        if np.max(np.abs(q - last)) < 1e-7:
            return q
        last = q
    return last


def joint_request(q0, q1, scale: float = 0.5, **extra) -> dict:
    return {"path": {"kind": "joint", "waypoints": [list(map(float, q0)), list(map(float, q1))]}, "grid": 300,
            "limits": {"velocity_scale": scale, "acceleration_scale": scale}, **extra}


def wait_end(events, execution_id: str, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        event = events.poll(0.1)
        if event and event.get("execution_id") == execution_id and event["event"] in END_KINDS:
            return event
    raise AssertionError(f"no end event for {execution_id}")


def events_until_end(events, execution_id: str, timeout: float = 30.0) -> list[dict]:
    out, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        event = events.poll(0.1)
        if event and event.get("execution_id") == execution_id:
            out.append(event)
            if event["event"] in END_KINDS:
                return out
    raise AssertionError(f"no end event for {execution_id}: {out}")


def wait_progress(client, fraction: float, timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = client.next_state(5.0)
        e = state.get("execution")
        if e and e["progress"] >= fraction:
            return state
    raise AssertionError(f"the execution did not reach {fraction:.0%}")


def wait_state(client, predicate, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = client.next_state(5.0)
        if predicate(state):
            return state
    raise AssertionError("the state never satisfied the condition")


def latched_rad(motion, profile, since: list[int]) -> np.ndarray:
    cols = [np.array([d.to_rad(c) for c in list(sim.latched_targets)[n:]])
            for d, sim, n in zip(profile.drives, motion.sim_arm.drives, since)]
    n = min(len(c) for c in cols)
    return np.stack([c[:n] for c in cols], axis=1)


def mark(motion) -> list[int]:
    return [len(d.latched_targets) for d in motion.sim_arm.drives]


def off_polyline(points: np.ndarray, corners: list[np.ndarray]) -> float:
    """Largest distance (rad) of joint-space points from the polyline through ``corners``."""
    best = np.full(len(points), np.inf)
    for a, b in zip(corners[:-1], corners[1:]):
        d = b - a
        t = np.clip(((points - a) @ d) / (d @ d), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + np.outer(t, d)), axis=1))
    return float(best.max())


def assert_within_limits(sent: np.ndarray, profile, scale: float) -> None:
    period = profile.servo_period
    velocity = np.abs(np.diff(sent, axis=0)) / period
    assert np.all(velocity <= profile.velocity_limits * scale * 1.001 + 1e-9), velocity.max(axis=0)


def run_in_thread(fn, *args):
    box: dict = {}

    def target():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t, box


def off_line(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance (rad) of joint-space points from the segment a→b."""
    return off_polyline(points, [a, b])



def fresh_state(client, timeout: float = 5.0) -> dict:
    """A state message made after this call (the second one received on a new subscription: the first may
    have been under way already when the action before this call ended)."""
    with client.subscribe("state") as sub:
        sub.get(timeout)
        return sub.get(timeout)
