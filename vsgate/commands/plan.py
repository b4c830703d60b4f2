"""`vsgate plan REQUEST.json [--out FILE]`: plan one request, print a summary, write the samples."""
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
        r = p.report
        ct = r["compute_time"]
        print(f"profile {r['profile']}, {r['path_kind']} path, length {r['path_length']:.4g}, grid {r['grid']}")
        print(f"duration {p.duration:.4f} s ({r['samples']} samples at {r['servo_period'] * 1e3:g} ms; "
              f"grid optimum {r['grid_duration']:.6f} s)")
        print(f"compute time {ct['total'] * 1e3:.2f} ms (to grid profile {ct['to_grid_profile'] * 1e3:.2f} ms), "
              f"sinking iterations {r['iterations']}, repair rounds {r['repair_rounds']}")
        peaks = ", ".join(f"{k} {max(v):.4f}" for k, v in r["peak_utilization"].items())
        print(f"peak utilization: {peaks}")
    if args.out:
        files = write_samples(p.samples, args.out, p.profile.name, p.profile.joint_names)
        print("wrote " + ", ".join(str(f) for f in files))
    return 0
