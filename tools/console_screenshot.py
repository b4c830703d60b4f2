"""The README's screenshot: the console during the demo program (docs/console.png).

Starts a simulated paper-arm cell (``vsgate serve --sim-drives``, twin drives, in its own process, recording
into a temporary directory) and a console, opens the page in the system's headless Chromium, loads the demo's
program, enables the drives, plans it at a plan-time override of 30 %, executes it (with the approach move)
and takes a full-page screenshot while the arm moves through the program: the page showing ``moving``, no
fault, the program's execution past a third. The picture is kept only if that execution then finishes
(a run that faults or stops is retried, up to ``--attempts`` times: the host is shared and stalls).

    .venv/bin/python tools/console_screenshot.py [--out docs/console.png] [--attempts 3]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

#: the page shows the program (not the approach move) running, past a third, and no fault
MOVING = ("vsgateConsole.last && vsgateConsole.last.status === 'moving' && !vsgateConsole.last.cause"
          " && vsgateConsole.last.execution && vsgateConsole.plan"
          # the program, not the approach move: an execution's duration counts its whole sample stream
          # (resampled and settled), a little longer than the plan's own, so no equality here
          " && vsgateConsole.last.execution.duration > 0.8 * vsgateConsole.plan.duration"
          " && vsgateConsole.last.execution.progress > 0.35"
          " && document.getElementById('status').textContent === 'moving'"
          " && document.getElementById('cause').classList.contains('hidden')")


FAULTED = "vsgateConsole.last && !!vsgateConsole.last.cause"


def attempt(page, shot: Path) -> str:
    """One run of the demo program in the page; the screenshot in ``shot``; the program's end event kind."""
    page.wait_for_function("window.vsgateConsole && vsgateConsole.states > 0")
    page.wait_for_function("vsgateConsole.last && vsgateConsole.last.status !== 'moving'")  # the last run ended
    page.wait_for_function("document.getElementById('example-select').options.length > 0")
    page.select_option("#example-select", "demo")
    page.click("#btn-load-example")
    page.wait_for_function("document.getElementById('request-text').value.length > 0")
    page.fill("#plan-override", "30")  # the demo at 30 % of the time-optimal speed: slow enough to watch
    answers = page.evaluate("vsgateConsole.answers.length")
    page.click("#btn-enable")
    page.wait_for_function(f"vsgateConsole.answers.length > {answers}")
    plans = page.evaluate("vsgateConsole.planAnswers")
    page.click("#btn-plan")
    page.wait_for_function(f"vsgateConsole.planAnswers > {plans}")
    page.wait_for_selector("#btn-execute:not([disabled])")
    page.click("#btn-execute")
    page.wait_for_function(f"({MOVING}) || ({FAULTED})")
    if page.evaluate(f"!({MOVING})"):
        return "fault: " + page.inner_text("#cause")
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(shot), full_page=True)
    still = page.evaluate(f"({MOVING})")  # the page drawn in the picture was still the moving one
    page.wait_for_function("vsgateConsole.last && vsgateConsole.last.execution === null"
                           " && vsgateConsole.last.status !== 'moving'")
    ends = page.evaluate("[...document.querySelectorAll('#events li')].map(li => li.className)")
    end = next((e for e in ends if e in ("finished", "stopped", "fault")), "none")  # newest first
    return end if still else f"{end} (no longer moving when the picture was taken)"


def main() -> int:
    from playwright.sync_api import sync_playwright

    from console_helpers import console_app, served
    from vsgate.console.cell import SimCell

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "console.png"))
    ap.add_argument("--attempts", type=int, default=3)
    args = ap.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    with tempfile.TemporaryDirectory(prefix="console-shot-") as tmp, \
            SimCell("paper-arm", sim_model="twin", record_dir=tmp).start(timeout=600) as cell, \
            console_app(cell.endpoint, robot="paper-arm", record_dir=Path(tmp)) as (app, _), served(app) as url, \
            sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        try:
            for n in range(1, args.attempts + 1):
                page = browser.new_page(viewport={"width": 1560, "height": 1250})
                page.set_default_timeout(600_000)  # a shared, loaded host (planning the demo took minutes at load 30)
                page.goto(url)
                shot = Path(tmp) / "console.png"
                end = attempt(page, shot)
                page.close()
                print(f"attempt {n}: the program's execution ended: {end}")
                if end == "finished":
                    shutil.copyfile(shot, args.out)
                    print(f"screenshot: {args.out}")
                    return 0
        finally:
            browser.close()
    print("console_screenshot: no run finished cleanly; the old picture is kept", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
