"""vsgate/commands/output/progress.py: one progress display (tqdm) for client execute, demo and replay; redrawn in place
on a terminal, one line per motion elsewhere."""
from __future__ import annotations

import io

from vsgate.commands.output.progress import ProgressDisplay


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_not_a_terminal_gets_one_line_per_motion_and_nothing_while_it_runs():
    stream = io.StringIO()
    bar = ProgressDisplay(stream)
    for k in range(101):
        bar.update(k * 0.01, 1.0, "loop 1/2")
    assert stream.getvalue() == ""
    bar.update(0.5, 2.0, "loop 2/2")  # a new label ends the previous motion's line
    bar.finish()
    bar.finish()  # idempotent
    assert stream.getvalue() == "loop 1/2: 100.0%    1.00 / 1.00 s\nloop 2/2:  25.0%    0.50 / 2.00 s\n"


def test_gateway_state_messages_and_a_completed_end():
    stream = io.StringIO()
    bar = ProgressDisplay(stream)
    bar.on_state({"q": [0.0]})  # no execution part: nothing
    bar.finish(completed=True)
    assert stream.getvalue() == ""
    bar.on_state({"execution": {"elapsed": 1.2, "duration": 3.0, "progress": 0.4}})
    bar.finish(completed=True)  # the end event came before the last state messages
    assert stream.getvalue() == "100.0%    3.00 / 3.00 s\n"


def test_a_terminal_gets_a_bar_redrawn_in_place():
    stream = Terminal()
    bar = ProgressDisplay(stream)
    bar.update(0.0, 2.0, "loop 1")
    bar.update(1.0, 2.0, "loop 1")
    bar.finish(completed=True)
    text = stream.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    assert "loop 1 [" in text and "100.0%    2.00 / 2.00 s" in text.splitlines()[-1]
