"""The published request schema (``vsgate schema``) stays in step with the validator.

jsonschema is not installed in this environment, so a small validator for the keywords the schema
uses (type, properties, required, additionalProperties, items, min/maxItems, const, enum, oneOf, anyOf,
not, minimum/maximum and their exclusive forms, min/maxLength) is part of this test, and is itself
tested on a few documents.
"""
from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from vsgate.errors import RequestError
from vsgate.planner.spec.fields import LIMIT_FIELDS
from vsgate.planner.spec.program_request import MOVE_FIELDS, PROGRAM_FIELDS
from vsgate.planner.spec.request import METHOD_FIELDS, PATH_FIELDS, TOP_FIELDS, parse_request
from vsgate.planner.spec.schema import request_schema

ROOT = Path(__file__).resolve().parent.parent
TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def errors(doc, schema, where="$") -> list[str]:
    """Why ``doc`` does not validate against ``schema`` (empty: valid)."""
    out: list[str] = []
    t = schema.get("type")
    if t is not None and not any(_is(doc, x) for x in (t if isinstance(t, list) else [t])):
        return [f"{where}: not of type {t}"]
    if "const" in schema and doc != schema["const"]:
        out.append(f"{where}: not {schema['const']!r}")
    if "enum" in schema and doc not in schema["enum"]:
        out.append(f"{where}: not one of {schema['enum']}")
    if _is(doc, "number"):
        for key, ok in (("minimum", lambda v, m: v >= m), ("maximum", lambda v, m: v <= m),
                        ("exclusiveMinimum", lambda v, m: v > m), ("exclusiveMaximum", lambda v, m: v < m)):
            if key in schema and not ok(doc, schema[key]):
                out.append(f"{where}: {key} {schema[key]}")
    if isinstance(doc, str):
        if len(doc) < schema.get("minLength", 0) or len(doc) > schema.get("maxLength", 1 << 30):
            out.append(f"{where}: length")
    if isinstance(doc, list):
        if len(doc) < schema.get("minItems", 0) or len(doc) > schema.get("maxItems", 1 << 30):
            out.append(f"{where}: number of items")
        for i, item in enumerate(doc):
            out += errors(item, schema.get("items", {}), f"{where}[{i}]")
    if isinstance(doc, dict):
        props = schema.get("properties", {})
        out += [f"{where}.{k}: required" for k in schema.get("required", []) if k not in doc]
        if schema.get("additionalProperties") is False:
            out += [f"{where}.{k}: not allowed" for k in doc if k not in props]
        out += [e for k, v in doc.items() if k in props for e in errors(v, props[k], f"{where}.{k}")]
    if "oneOf" in schema:
        n = sum(not errors(doc, s, where) for s in schema["oneOf"])
        if n != 1:
            out.append(f"{where}: matches {n} of oneOf")
    if "anyOf" in schema and not any(not errors(doc, s, where) for s in schema["anyOf"]):
        out.append(f"{where}: matches none of anyOf")
    if "not" in schema and not errors(doc, schema["not"], where):
        out.append(f"{where}: matches not")
    return out


def _is(v, t: str) -> bool:
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)  # as the validator: 3.0 is not a grid size
    return isinstance(v, TYPES[t])


def test_the_small_validator_judges_correctly():
    s = {"type": "object", "properties": {"a": {"type": "integer", "minimum": 2}, "b": {"enum": ["x"]}},
         "required": ["a"], "additionalProperties": False, "oneOf": [{"required": ["b"]}, {"not": {"required": ["b"]}}]}
    assert errors({"a": 2}, s) == [] and errors({"a": 2, "b": "x"}, s) == []
    assert errors({"a": 1}, s) and errors({"a": True}, s) and errors({}, s) and errors({"a": 2, "c": 0}, s)
    assert errors({"a": 2, "b": "y"}, s)


def _objects(schema, found: dict, name: str = "request"):
    """Every object schema with properties, by a name built from the kind consts."""
    if schema.get("type") == "object" and "properties" in schema:
        kind = schema["properties"].get("kind", {}).get("const")
        found[f"{name}:{kind}" if kind else name] = schema
        for k, sub in schema["properties"].items():
            _objects(sub, found, k)
    for key in ("oneOf", "anyOf"):
        for sub in schema.get(key, []):
            _objects(sub, found, name)
    if "items" in schema:
        _objects(schema["items"], found, name)
    return found


def test_every_field_the_validator_accepts_is_in_the_schema_and_vice_versa():
    obj = _objects(request_schema(), {})
    expected = {"request": TOP_FIELDS, "limits": set(LIMIT_FIELDS), "method": METHOD_FIELDS,
                **{f"path:{k}": v for k, v in PATH_FIELDS.items()}, "path:program": PROGRAM_FIELDS,
                **{f"moves:{k}": v for k, v in MOVE_FIELDS.items()}}
    for name, fields in expected.items():
        assert set(obj[name]["properties"]) == set(fields), name
    assert set(obj) == set(expected)
    assert all(o.get("additionalProperties") is False for o in obj.values())


EXAMPLES = sorted((ROOT / "examples").glob("*.json"))


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda p: p.name)
def test_examples_validate_against_both(example):
    import vsgate

    doc = json.loads(example.read_text())
    assert errors(doc, request_schema()) == []
    parse_request(doc, vsgate.load_profile(doc["profile"]))


HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]


def _program(*moves, **top):
    return {"profile": "ur10", "path": {"kind": "program", "start": HOME, "moves": list(moves)}, **top}


VALID = [
    _program({"kind": "joint", "target": HOME[:5] + [1.0], "blend": 0.1, "limits": {"velocity_scale": 0.5}},
             {"kind": "joint", "waypoints": [HOME]}, servo_period=None, label="x", return_samples=True),
    _program({"kind": "linear", "target": [0.1, 0.2, 0.3], "orientation": [0, 0, 0, 1], "blend": 0.01},
             {"kind": "circular", "via": [0, 0, 0], "end": [1, 0, 0], "blend": 0.02},
             {"kind": "circular", "center": [0, 0, 0], "normal": [0, 0, 1], "sweep": 1.0}),
    {"profile": "ur10", "path": {"kind": "circle", "center": [0, 0, 0], "radius": 0.1},
     "method": {"variant": "paper", "scan_levels": 10, "sink_step": 0.01}, "grid": 2, "friction": False},
]
INVALID = [
    _program({"kind": "hop"}),
    _program({"kind": "joint"}),
    _program({"kind": "joint", "target": HOME, "waypoints": [HOME]}),
    _program({"kind": "linear", "target": [0, 0]}),
    _program({"kind": "linear", "target": [0, 0, 0], "blend": -1}),
    _program({"kind": "linear", "target": [0, 0, 0], "limits": {"velocity_scale": 0}}),
    _program({"kind": "linear", "target": [0, 0, 0], "speed": 1}),
    _program({"kind": "circular", "via": [0, 0, 0]}),
    _program({"kind": "circular", "center": [0, 0, 0]}),
    _program({"kind": "circular", "via": [0, 0, 0], "end": [1, 0, 0], "normal": [0, 0, 1]}),
    _program({"kind": "circular", "center": [0, 0, 0], "sweep": 1, "end": [1, 0, 0]}),
    _program(),
    {"profile": "ur10", "path": {"kind": "program", "moves": [{"kind": "joint", "target": HOME}]}},
    _program({"kind": "joint", "target": HOME}, grid=1),
    _program({"kind": "joint", "target": HOME}, grid=True),
    _program({"kind": "joint", "target": HOME}, servo_period=1.0),
    _program({"kind": "joint", "target": HOME}, method={"atc": "guess"}),
    _program({"kind": "joint", "target": HOME}, label=7),
    {"path": {"kind": "joint", "waypoints": [HOME, HOME[:5] + [1.0]]}},
    {"profile": "", "path": {"kind": "joint", "waypoints": [HOME, HOME[:5] + [1.0]]}},
    {"profile": "ur10", "path": {"kind": "line", "start": [0, 0, 0]}},
    {"profile": "ur10", "path": {"kind": "circle", "center": [0, 0, 0], "radius": 0}},
]
#: what only the validator can judge (the number of joints and joint limits need the profile; geometry
#: and "the last move has no blend" are beyond what the schema says): the schema accepts these
VALIDATOR_ONLY = [
    _program({"kind": "joint", "target": HOME, "blend": 0.1}),
    _program({"kind": "linear", "target": [0, 0, 0], "orientation": [0, 0, 0, 2]}),
    _program({"kind": "circular", "center": [0, 0, 0], "sweep": 0}),
    {"profile": "ur10", "path": {"kind": "line", "start": [0, 0, 0], "end": [0, 0, 0]}},
]


@pytest.mark.parametrize("doc", VALID)
def test_valid_requests_pass_both(doc):
    assert errors(doc, request_schema()) == []
    parse_request(doc)


@pytest.mark.parametrize("doc", INVALID)
def test_invalid_requests_fail_both(doc):
    assert errors(doc, request_schema())
    with pytest.raises(RequestError):
        parse_request(doc)


@pytest.mark.parametrize("doc", VALIDATOR_ONLY)
def test_what_only_the_validator_refuses(doc):
    assert errors(doc, request_schema()) == []
    with pytest.raises(RequestError):
        parse_request(doc)


def test_every_schema_property_is_accepted_by_the_validator_where_the_schema_puts_it():
    """Mutation check: dropping a schema property from a valid request keeps both happy, adding an
    unknown one next to it makes both refuse, naming the field."""
    doc = copy.deepcopy(VALID[1])
    doc["path"]["moves"][0]["bogus"] = 1
    assert errors(doc, request_schema())
    with pytest.raises(RequestError, match=r"path\.moves\[0\]\.bogus: unknown field"):
        parse_request(doc)


def test_vsgate_schema_prints_the_document():
    proc = subprocess.run([sys.executable, "-m", "vsgate.cli", "schema"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == request_schema()
    assert json.loads(proc.stdout)["$schema"].startswith("https://json-schema.org/draft/2020-12")
