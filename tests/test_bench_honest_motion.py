"""tools/bench_honest_motion.py's smallest case once, through the real cross-process cell (python-can-remote bus
server, ``vsgate sim-drives --model kinematic``, ``vsgate serve``, ``vsgate client execute``, a bus sniffer):
drives frozen (SIGSTOP 0.5–1 s, SIGCONT) mid-motion end the execution in a fault with its id, naming a node,
the client exits non-zero, and the execution's ``result`` event follows. Sequence only: no time is asserted."""
from __future__ import annotations

from tools import bench_honest_motion as bench


def test_frozen_drives_end_the_execution_in_a_fault_and_the_client_exits_non_zero():
    case = bench.cases("kinematic")["freeze"]
    (run,), rigs = bench.run_case(case, 1, seed=1)
    assert rigs == 1
    assert run.execution_id is not None, run
    assert run.freezes and run.freezes[0] >= 0.5, run
    assert run.outcome.startswith("fault:"), run
    assert run.fault["execution_id"] == run.execution_id and run.fault["node"] in bench.NODES, run.fault
    assert run.fault["message"], run.fault
    assert run.exit_code not in (0, None), (run.exit_code, run.client_tail)
    assert run.result_event, run
    assert run.passed, run
    assert len(run.final_error) == len(bench.NODES)
