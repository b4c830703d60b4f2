"""Every execution gets its outcome (vsgate.gateway.motion_control.loop_motion over the servo loop): one ``fault`` at detection and
one ``result`` once the stop is over, both with the execution id, whatever else faults meanwhile. Here every drive
dies mid-motion: the loop keeps seeing them silent while it stops, which must not become a second, idle-style fault
that takes the execution's result away. Lock-step pacing (tests/conftest.py), no Zenoh needed: the gateway's event
sink is a list."""
from __future__ import annotations

import time

from vsgate.gateway.motion_control.loop_motion import LoopMotion


def test_drives_dying_mid_motion_give_exactly_one_fault_and_one_result_with_the_execution_id(loop_rig):
    rig = loop_rig
    motion = LoopMotion(rig.session)
    events: list[dict] = []
    motion.set_event_sink(events.append)

    def die():
        for d in rig.arm:
            d.go_silent()
        rig.lockstep.skip.update(rig.loop.node_ids)

    rig.lockstep.at(20, die)
    rig.mark()
    motion.start("exec-1", rig.quintic([0.2] * 6))
    deadline = time.monotonic() + 60
    while not any(e["event"] == "result" for e in events) and time.monotonic() < deadline:
        time.sleep(0.01)
    syncs = rig.loop.syncs_sent
    while rig.loop.syncs_sent < syncs + 30 and time.monotonic() < deadline:  # the loop goes on, drives still silent
        time.sleep(0.01)
    kinds = [(e["event"], e.get("execution_id")) for e in events]
    assert kinds == [("started", "exec-1"), ("fault", "exec-1"), ("result", "exec-1")], kinds
    fault, result = events[1], events[2]
    assert fault["kind"] == "feedback_lost" and fault["message"].startswith("nodes 1, 2, 3, 4, 5, 6:")
    assert result["completed"] is False and result["kind"] == "feedback_lost"
    assert set(result["unconfirmed_nodes"]) == set(rig.loop.node_ids)
    assert result["statistics"]["stop_cause"]["kind"] == "feedback_lost"
    assert motion.execution_id is None  # the next execution may start
