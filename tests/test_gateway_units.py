"""Gateway building blocks without a network: config policy, payload decoding, worker lanes, LRU store."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from vsgate.errors import RequestError
from vsgate.gateway.config import (DEFAULT_ENDPOINT, ZenohConfigError, ZenohSettings, build_config,
                                   effective_endpoints, exposure_warnings, is_loopback_endpoint, multicast_enabled)
from vsgate.gateway.protocol import Keys, PayloadTooLarge, decode_json_object, to_json_bytes
from vsgate.gateway.store import LruStore
from vsgate.gateway.lanes import WorkerPool

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "zenoh"


# ---------------------------------------------------------------- config
def test_default_config_is_peer_loopback_without_multicast():
    config = build_config(ZenohSettings(loopback_only=True))
    assert effective_endpoints(config, "listen") == [DEFAULT_ENDPOINT]
    assert not multicast_enabled(config)
    assert exposure_warnings(config) == []


def test_loopback_policy_refuses_all_address_listen_and_multicast(tmp_path):
    with pytest.raises(ZenohConfigError, match="listen endpoint 'tcp/0.0.0.0:7447'"):
        build_config(ZenohSettings(listen=("tcp/0.0.0.0:7447",), loopback_only=True))
    with pytest.raises(ZenohConfigError, match="connect endpoint 'tcp/192.168.1.5:7447'"):
        build_config(ZenohSettings(connect=("tcp/192.168.1.5:7447",), loopback_only=True))
    # a file that says nothing about scouting or listen gets zenoh's defaults: multicast on, listen on [::]
    bare = tmp_path / "bare.json5"
    bare.write_text("{ mode: 'peer' }")
    with pytest.raises(ZenohConfigError) as info:
        build_config(ZenohSettings(config_file=str(bare), loopback_only=True))
    assert "multicast" in str(info.value) and "tcp/[::]:0" in str(info.value)
    # outside tests the same file is allowed but reported
    config = build_config(ZenohSettings(config_file=str(bare)))
    assert len(exposure_warnings(config)) == 2


def test_cli_endpoints_override_the_file():
    config = build_config(ZenohSettings(config_file=str(EXAMPLES / "gateway-peer.json5"),
                                        listen=("tcp/127.0.0.1:17001",), loopback_only=True))
    assert effective_endpoints(config, "listen") == ["tcp/127.0.0.1:17001"]


@pytest.mark.parametrize("name", sorted(p.name for p in EXAMPLES.glob("*.json5")))
def test_shipped_examples_listen_on_loopback_only_with_multicast_off(name):
    config = build_config(ZenohSettings(config_file=str(EXAMPLES / name), loopback_only=True))
    assert not multicast_enabled(config)
    for ep in effective_endpoints(config, "listen") + effective_endpoints(config, "connect"):
        assert ep.startswith("tcp/127.0.0.1:"), ep


def test_acl_example_dictionary_path_is_resolved_next_to_the_file():
    config = build_config(ZenohSettings(config_file=str(EXAMPLES / "gateway-acl.json5")))
    path = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    assert Path(path) == (EXAMPLES / "users.txt").resolve()
    assert json.loads(config.get_json("access_control/enabled")) is True


def test_missing_or_broken_config_file_is_named(tmp_path):
    with pytest.raises(ZenohConfigError, match="not found"):
        build_config(ZenohSettings(config_file=str(tmp_path / "nope.json5")))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="broken.json5"):
        build_config(ZenohSettings(config_file=str(broken)))


def test_loopback_endpoint_classification():
    assert is_loopback_endpoint("tcp/127.0.0.1:7447")
    assert is_loopback_endpoint("tcp/[::1]:7447")
    assert is_loopback_endpoint("tcp/localhost:7447")
    assert not is_loopback_endpoint("tcp/[::]:0")
    assert not is_loopback_endpoint("tcp/10.0.0.1:7447")
    assert not is_loopback_endpoint("udp/224.0.0.224:7446")


# ---------------------------------------------------------------- payloads
@pytest.mark.parametrize("payload, encoding, match", [
    (b"", None, "empty payload"),
    (b"{", None, "not valid JSON"),
    (b'{"grid": NaN}', None, "NaN"),
    (b'{"grid": -Infinity}', None, "Infinity"),
    (b"\xff\xfe{}", None, "not UTF-8"),
    (b"[1, 2]", None, "must be a JSON object, got list"),
    (b"{}", "application/cbor", "encoding 'application/cbor' not supported"),
    (b"[" * 100_000 + b"]" * 100_000, None, "nested too deeply|not valid JSON"),
])
def test_bad_payloads_are_named(payload, encoding, match):
    with pytest.raises(RequestError, match=match):
        decode_json_object(payload, encoding)


def test_size_limit_is_checked_before_parsing():
    with pytest.raises(PayloadTooLarge, match="exceeds the limit of 100 bytes") as info:
        decode_json_object(b" " * 101, None, limit=100)
    assert info.value.code == "too_large"


def test_good_payload_and_strict_output():
    assert decode_json_object(b'{"a": [1.5]}', "application/json") == {"a": [1.5]}
    assert json.loads(to_json_bytes({"x": float("nan"), "y": [1.0, float("inf")]})) == {"x": None, "y": [1.0, None]}


@pytest.mark.parametrize("robot", ["", "a/b", "a*", "arm$1", " arm"])
def test_robot_name_must_be_one_key_chunk(robot):
    with pytest.raises(RequestError, match="robot name"):
        Keys(robot)


# ---------------------------------------------------------------- workers and store
def test_worker_pool_refuses_when_full_and_runs_everything_accepted():
    gate = threading.Event()
    done = []
    pool = WorkerPool("t", workers=1, capacity=2)
    try:
        assert pool.submit(lambda: (gate.wait(5), done.append(0)))
        # the worker may or may not have picked the first job yet: fill until refused
        accepted = 1
        while pool.submit(lambda: done.append(1)):
            accepted += 1
            assert accepted <= 3
        assert accepted in (2, 3)
        gate.set()
    finally:
        pool.close()
    assert len(done) == accepted
    assert not pool.submit(lambda: None)  # closed


def test_worker_survives_a_failing_job():
    done = threading.Event()
    pool = WorkerPool("t", workers=1, capacity=4)
    try:
        pool.submit(lambda: 1 / 0)
        pool.submit(done.set)
        assert done.wait(5)
    finally:
        pool.close()


def test_lru_store_evicts_least_recently_used():
    store: LruStore[int] = LruStore(2)
    store.put("a", 1)
    store.put("b", 2)
    assert store.get("a") == 1  # refresh a
    store.put("c", 3)
    assert "b" not in store and store.get("a") == 1 and store.get("c") == 3
    assert len(store) == 2
