"""`vsgate schema`: print the plan request schema (programs included) as a JSON Schema document."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--compact", action="store_true", help="one line instead of indented JSON")


def run(args) -> int:
    from vsgate.planner.spec.schema import request_schema

    print(json.dumps(request_schema(), indent=None if args.compact else 2, ensure_ascii=False))
    return 0
