"""`vsgate plan REQUEST.json [--out FILE]`: plan one request, print a summary, write the samples.

The summary (:mod:`vsgate.commands.output.plan_text`) is text for people: duration, samples, compute time, peak
utilization, and a program's moves and blends as a table; ``--json`` prints the full report as JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vsgate.errors import RequestError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("request", help="plan request JSON file (see README), or - for standard input")
    p.add_argument("--out", help="write the sampled trajectory to FILE.npz and FILE.csv")
    p.add_argument("--json", action="store_true", help="print the full report as JSON instead of a summary")


def run(args) -> int:
    from vsgate.planner.planning import plan
    from vsgate.planner.trajectory_io import write_samples

    if args.request == "-":
        text = sys.stdin.read()
    else:
        try:
            text = Path(args.request).read_text()
        except OSError as exc:
            raise RequestError(f"cannot read request file {args.request}: {exc.strerror}") from None
    p = plan(text)
    if args.json:
        print(json.dumps(p.report, indent=2))
    else:
        from vsgate.commands.output.plan_text import report_lines

        print("\n".join(report_lines(p.report, duration=p.duration)))
    if args.out:
        files = write_samples(p.samples, args.out, p.profile.name, p.profile.joint_names)
        print("wrote " + ", ".join(str(f) for f in files))
    return 0
