"""The JavaScript payload formatter (badge.js) under node: all vectors, parity with the Python
codec on random input, network-server conventions, and the generated codec YAML."""

from __future__ import annotations

import json
import random
import re
import struct
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from fusion.uplink import Fix, Segment, Status, Uplink
from ingest.codec import (
    DecodeError,
    command_to_json,
    decode_downlink,
    decode_uplink,
    encode_uplink,
    uplink_to_json,
)
from ingest.formatter import generate
from tests.tools import require_tool

from .codec_file_schema import CODEC_FILE_SCHEMA
from .vectors import vectors

BADGE_JS = Path(generate.__file__).resolve().parent / "badge.js"
RUNNER = Path(__file__).resolve().parent / "run_formatter.js"


def _node() -> str:
    return require_tool("node", "the JavaScript payload formatter")


def run_js(requests: list[dict[str, Any]]) -> list[Any]:
    """Call badge.js functions in a fresh V8 context; returns each call's result."""
    completed = subprocess.run(
        [_node(), str(RUNNER), str(BADGE_JS)],
        input=json.dumps(requests),
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    results = json.loads(completed.stdout)
    assert len(results) == len(requests)
    for request, result in zip(requests, results):
        assert "exception" not in result, f"{request['fn']} threw {result['exception']!r}"
    return [result["result"] for result in results]


def _uplink_request(payload: bytes, f_port: int = 1) -> dict[str, Any]:
    return {"fn": "decodeUplink", "input": {"fPort": f_port, "bytes": list(payload)}}


def _python_uplink(payload: bytes) -> dict[str, Any]:
    """What badge.js must return for ``payload``, according to the Python codec."""
    try:
        return {"data": uplink_to_json(decode_uplink(payload))}
    except DecodeError as error:
        return {"errors": [str(error)]}


def _python_downlink(payload: bytes) -> dict[str, Any]:
    decoded = decode_downlink(payload)
    result: dict[str, Any] = {"data": {"commands": [command_to_json(c) for c in decoded]}}
    if decoded.warnings:
        result["warnings"] = decoded.warnings
    return result


def test_all_vectors() -> None:
    data = vectors()
    requests = [_uplink_request(bytes.fromhex(v["hex"]), v["fPort"]) for v in data["uplinks"]]
    requests += [_uplink_request(bytes.fromhex(v["hex"]), v["fPort"]) for v in data["invalid_uplinks"]]
    requests += [{"fn": "encodeDownlink", "input": {"data": {"commands": v["commands"]}}} for v in data["downlinks"]]
    requests += [
        {"fn": "decodeDownlink", "input": {"fPort": v["fPort"], "bytes": list(bytes.fromhex(v["hex"]))}}
        for v in data["downlinks"]
    ]
    results = iter(run_js(requests))
    for vector in data["uplinks"]:
        result = next(results)
        assert set(result) == {"data"}, result
        decoded = result["data"]
        expected = vector["decoded"]
        assert json.dumps(_rounded(decoded), sort_keys=True) == json.dumps(_rounded(expected), sort_keys=True)
        _assert_close(decoded, expected)
    for vector in data["invalid_uplinks"]:
        result = next(results)
        assert set(result) == {"errors"} and len(result["errors"]) == 1, result
        assert vector["error"] in result["errors"][0]
    for vector in data["downlinks"]:
        assert next(results) == {"bytes": list(bytes.fromhex(vector["hex"])), "fPort": 2}
    for vector in data["downlinks"]:
        assert next(results) == {"data": {"commands": vector["commands"]}}


def _rounded(value: Any) -> Any:
    """Structure with numbers normalised (JSON writes 30.0 as 30), for a shape comparison."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return round(float(value), 6)
    return value


def _assert_close(actual: Any, expected: Any) -> None:
    if isinstance(expected, dict):
        for key in expected:
            _assert_close(actual[key], expected[key])
    elif isinstance(expected, list):
        for a, e in zip(actual, expected, strict=True):
            _assert_close(a, e)
    elif isinstance(expected, float):
        assert abs(actual - expected) <= 1e-9
    else:
        assert actual == expected


def _random_record(rng: random.Random) -> Uplink:
    segments = tuple(
        Segment(
            rng.randint(0, 255),
            rng.randint(1, 0xFFFF) / 10,
            rng.randint(0, 0xFFFF) / 100,
            rng.randint(-0x8000, 0x7FFF) / 100,
        )
        for _ in range(rng.randint(0, 5))
    )
    fix = None
    if rng.random() < 0.6:
        fix = Fix(
            rng.randint(0, 0xFFFF) / 10,
            rng.randint(-900_000_000, 900_000_000) / 1e7,
            rng.randint(-1_800_000_000, 1_800_000_000) / 1e7,
            rng.randint(-0x8000, 0x7FFF),
            rng.randint(0, 0xFFFF) / 100,
            None if rng.random() < 0.3 else rng.randint(0, 35999) / 100,
            None if rng.random() < 0.3 else rng.randint(0, 254),
        )
    status = None
    if rng.random() < 0.5:
        status = Status(
            None if rng.random() < 0.2 else rng.randint(0, 100), rng.randint(0, 255), rng.randint(-128, 127)
        )
    return Uplink(rng.randint(0, 2**32 - 1), segments, fix, status, rng.random() < 0.5, rng.random() < 0.5)


def _corpus(seed: int, count: int) -> list[bytes]:
    """Valid payloads, single-byte mutations of them (which hit every field rule) and junk."""
    rng = random.Random(seed)
    payloads: list[bytes] = []
    for _ in range(count):
        payload = bytearray(encode_uplink(_random_record(rng)))
        choice = rng.random()
        if choice < 0.4 and len(payload) > 6:
            position = rng.randrange(6, len(payload))
            payload[position] = rng.choice([0x00, 0x7F, 0x80, 0xFE, 0xFF, rng.randrange(256)])
        elif choice < 0.5:
            payload = payload[: rng.randrange(len(payload) + 1)]
        elif choice < 0.55:
            payload[0] = rng.randrange(256)
        elif choice < 0.6:
            payload = bytearray(rng.randbytes(rng.randrange(40)))
        payloads.append(bytes(payload))
    # every rule at its boundary, both sides
    edges = [-(2**31), -1_800_000_001, -1_800_000_000, -900_000_001, -900_000_000, 0,
             900_000_000, 900_000_001, 1_800_000_000, 1_800_000_001, 2**31 - 1]
    payloads += [struct.pack(">BIBHiihHHB", 0x11, 0, 0, 0, lat, 0, 0, 0, 0xFFFF, 0xFF) for lat in edges]
    payloads += [struct.pack(">BIBHiihHHB", 0x11, 0, 0, 0, 0, lon, 0, 0, 0xFFFF, 0xFF) for lon in edges]
    payloads += [
        struct.pack(">BIBHiihHHB", 0x11, 0, 0, 0, 0, 0, 0, 0, course, cacc)
        for course in (0, 35999, 36000, 65534, 65535) for cacc in (0, 254, 255)
    ]
    payloads += [struct.pack(">BIBBBb", 0x14, 0, 0, battery, 1, -1) for battery in (0, 100, 101, 254, 255)]
    payloads += [struct.pack(">BIBBHHh", 0x10, 0, 1, 1, duration, 0, 0) for duration in (0, 1, 65535)]
    return payloads


def test_parity_with_python_codec_on_random_uplinks() -> None:
    payloads = _corpus(seed=20251212, count=3000)
    results = run_js([_uplink_request(payload) for payload in payloads])
    kinds = {"data": 0, "errors": 0}
    for payload, result in zip(payloads, results):
        expected = _python_uplink(payload)
        assert result == expected, payload.hex()
        kinds[next(iter(expected))] += 1
    assert kinds["data"] > 500 and kinds["errors"] > 500  # both paths well exercised


def test_parity_with_python_codec_on_random_downlinks() -> None:
    rng = random.Random(7)
    payloads = [rng.randbytes(rng.randrange(12)) for _ in range(500)]
    payloads += [bytes([rng.choice([1, 2, 3, 4]), rng.randrange(256), rng.randrange(256)]) for _ in range(200)]
    results = run_js([{"fn": "decodeDownlink", "input": {"fPort": 2, "bytes": list(p)}} for p in payloads])
    for payload, result in zip(payloads, results):
        assert result == _python_downlink(payload), payload.hex()


def test_network_server_conventions() -> None:
    results = run_js(
        [
            _uplink_request(bytes.fromhex(vectors()["uplinks"][0]["hex"]), f_port=3),
            {"fn": "decodeDownlink", "input": {"fPort": 1, "bytes": [2]}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": []}}},
            {"fn": "encodeDownlink", "input": {"data": {}}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": [{"cmd": "reboot"}]}}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": [{"cmd": "alert", "code": 9}]}}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": [{"cmd": "gnss_interval", "seconds": 70000}]}}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": [{"cmd": "uplink_interval", "seconds": 1.5}]}}},
            {"fn": "encodeDownlink", "input": {"data": {"commands": [{"cmd": "uplink_interval", "seconds": 65535}]}}},
            {"fn": "decodeUplink", "input": {"bytes": list(bytes.fromhex(vectors()["uplinks"][1]["hex"]))}},
        ]
    )
    assert results[0] == {"errors": ["unexpected fPort 3 (badge uplinks use fPort 1)"]}
    assert results[1] == {"errors": ["unexpected fPort 1 (badge downlinks use fPort 2)"]}
    assert results[2] == {"errors": ["a downlink needs at least one command"]}
    assert results[3] == {"errors": ["data.commands must be a list of commands"]}
    assert results[4] == {"errors": ['command 0: unknown command "reboot"']}
    assert results[5] == {"errors": ["command 0 alert code 9 unknown (1..4)"]}
    assert results[6] == {"errors": ["command 0 gnss_interval seconds 70000 out of range (0..65535)"]}
    assert results[7] == {"errors": ["command 0 uplink_interval seconds must be an integer"]}
    assert results[8] == {"bytes": [3, 255, 255], "fPort": 2}
    assert "data" in results[9]  # fPort absent (e.g. a console test): decoded as an uplink


def test_formatter_is_plain_es5() -> None:
    """TTS's engine and ChirpStack's goja need ES5: no let/const, arrows, classes, templates."""
    source = re.sub(r"//[^\n]*", "", BADGE_JS.read_text())
    for pattern in (r"\blet\s", r"\bconst\s", r"=>", r"\bclass\s", "`", r"\bimport\b", r"\bexport\b", r"\brequire\("):
        assert re.search(pattern, source) is None, pattern


def test_codec_yaml_is_generated_from_vectors() -> None:
    committed = generate.CODEC_PATH.read_text()
    assert committed == generate.generate(), "run: python -m ingest.formatter.generate"
    assert generate.main(["--check"]) == 0
    document = yaml.safe_load(committed)
    assert document == generate.codec_document(vectors())
    assert {section["fileName"] for section in document.values()} == {"badge.js"}


def test_generator_check_detects_stale_file(tmp_path: Path) -> None:
    stale = tmp_path / "badge-codec.yaml"
    stale.write_text(generate.generate().replace("fix_now", "fix_later"))
    assert generate.main(["--check", "--output", str(stale)]) == 1
    assert generate.main(["--output", str(stale)]) == 0
    assert generate.main(["--check", "--output", str(stale)]) == 0


def _codec_file_errors(document: Any) -> list[str]:
    validator = jsonschema.Draft7Validator(CODEC_FILE_SCHEMA)
    return [f"{'/'.join(map(str, error.absolute_path))}: {error.message}" for error in validator.iter_errors(document)]


def test_codec_yaml_meets_device_repository_schema() -> None:
    """The device repository's validator rejects the whole codec when one example breaks its schema."""
    jsonschema.Draft7Validator.check_schema(CODEC_FILE_SCHEMA)
    assert _codec_file_errors(yaml.safe_load(generate.CODEC_PATH.read_text())) == []


@pytest.mark.parametrize(
    ("section", "field", "value"),
    [
        ("uplinkDecoder", "bytes", []),  # the FRMPayload of an example has at least one byte
        ("uplinkDecoder", "bytes", [0] * 257),
        ("uplinkDecoder", "bytes", [256]),
        ("uplinkDecoder", "fPort", 0),
        ("downlinkDecoder", "bytes", []),
    ],
)
def test_codec_file_schema_rejects_bad_inputs(section: str, field: str, value: Any) -> None:
    document = yaml.safe_load(generate.CODEC_PATH.read_text())
    document[section]["examples"][0]["input"][field] = value
    assert _codec_file_errors(document) != []


def test_codec_file_schema_rejects_bad_outputs() -> None:
    document = yaml.safe_load(generate.CODEC_PATH.read_text())
    document["downlinkEncoder"]["examples"][0]["output"] = {"fPort": 2}  # no bytes and no errors
    document["uplinkDecoder"]["examples"][0]["output"] = {"errors": []}  # no data and no error
    document["uplinkDecoder"]["fileName"] = "Badge.js"
    document["extra"] = {}
    assert len(_codec_file_errors(document)) == 4


def test_generator_leaves_out_vectors_the_schema_cannot_hold(tmp_path: Path) -> None:
    data = vectors()
    document = generate.codec_document(data)
    described = {example["description"] for example in document["uplinkDecoder"]["examples"]}
    for vector in data["uplinks"] + data["invalid_uplinks"]:
        payload_bytes = len(bytes.fromhex(vector["hex"]))
        name = vector["name"] if vector in data["uplinks"] else f"invalid: {vector['name']}"
        assert (name in described) == (1 <= payload_bytes <= 256), name
    assert any(not vector["hex"] for vector in data["invalid_uplinks"])  # the case this rule is for


def test_codec_yaml_examples_hold_under_node() -> None:
    """What the device repository's validation does: run every example through the codec and
    compare the result with the example's output by deep equality (lodash ``isEqual``; JSON has
    one number type, so 30 equals 30.0 there as it does in Python)."""
    document = yaml.safe_load(generate.CODEC_PATH.read_text())
    functions = {
        "uplinkDecoder": "decodeUplink", "downlinkEncoder": "encodeDownlink", "downlinkDecoder": "decodeDownlink"
    }
    requests, expected = [], []
    for section, function in functions.items():
        for example in document[section]["examples"]:
            requests.append({"fn": function, "input": example["input"]})
            expected.append(example["output"])
    for request, result, output in zip(requests, run_js(requests), expected):
        assert result == output, request
