"""Python codec against the shared vectors, the protocol's rules and round-trip properties."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.uplink import Fix, Segment, Status, Uplink
from ingest.codec import (
    Alert,
    AlertCode,
    DecodeError,
    EncodeError,
    FixNow,
    GnssInterval,
    UplinkInterval,
    command_from_json,
    command_to_json,
    decode_downlink,
    decode_uplink,
    encode_downlink,
    encode_uplink,
    uplink_from_json,
    uplink_to_json,
)

from .vectors import SHARED_DIR, VECTORS_PATH, vectors


def _close(actual: object, expected: object, path: str = "") -> None:
    """Recursive equality with floats compared to 1e-9 (the protocol's stated tolerance)."""
    if isinstance(expected, float) and isinstance(actual, (int, float)) and not isinstance(actual, bool):
        assert abs(actual - expected) <= 1e-9, f"{path}: {actual} != {expected}"
    elif isinstance(expected, dict):
        assert isinstance(actual, dict) and actual.keys() == expected.keys(), f"{path}: keys"
        for key in expected:
            _close(actual[key], expected[key], f"{path}.{key}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), f"{path}: length"
        for index, (a, e) in enumerate(zip(actual, expected)):
            _close(a, e, f"{path}[{index}]")
    else:
        assert actual == expected and type(actual) is type(expected), f"{path}: {actual!r} != {expected!r}"


def test_vendored_copies_match_shared() -> None:
    shared = SHARED_DIR / "protocol" / "vectors.json"
    if not shared.exists():
        pytest.skip(f"{shared} not present on this machine: nothing to compare the copies with")
    assert VECTORS_PATH.read_bytes() == shared.read_bytes()
    for copy in (VECTORS_PATH.parents[2] / "tests" / "ingest" / "data").glob("*.json"):
        assert copy.read_bytes() == (SHARED_DIR / "examples" / copy.name).read_bytes()


@pytest.mark.parametrize("vector", vectors()["uplinks"], ids=lambda v: v["name"])
def test_valid_vectors_decode(vector: dict) -> None:
    uplink = decode_uplink(bytes.fromhex(vector["hex"]))
    _close(uplink_to_json(uplink), vector["decoded"])
    assert encode_uplink(uplink).hex() == vector["hex"]
    assert encode_uplink(uplink_from_json(vector["decoded"])).hex() == vector["hex"]


def test_valid_vectors_map_to_domain_fields() -> None:
    florianopolis = decode_uplink(bytes.fromhex(vectors()["uplinks"][2]["hex"]))
    assert florianopolis.fix is not None
    assert florianopolis.fix.lat == pytest.approx(-27.6010203, abs=1e-12)
    assert florianopolis.fix.course_deg == pytest.approx(87.25)
    assert florianopolis.fix_time_s == pytest.approx(1765540904.2)
    assert florianopolis.end_s == pytest.approx(1765540910.1)
    extremes = decode_uplink(bytes.fromhex(vectors()["uplinks"][4]["hex"]))
    assert extremes.segments == (Segment(255, 6553.5, 655.35, -327.68),)
    assert extremes.status == Status(None, 255, -40)
    assert extremes.fix_failed and not extremes.panic


@pytest.mark.parametrize("vector", vectors()["invalid_uplinks"], ids=lambda v: v["name"])
def test_invalid_vectors_rejected(vector: dict) -> None:
    with pytest.raises(DecodeError) as caught:
        decode_uplink(bytes.fromhex(vector["hex"]))
    assert vector["error"] in str(caught.value)


def _fix_payload(lat_raw: int = 0, lon_raw: int = 0, course_raw: int = 0xFFFF) -> bytes:
    return bytes((0x11,)) + struct.pack(">IB", 1765540800, 0) + struct.pack(
        ">HiihHHB", 0, lat_raw, lon_raw, 0, 250, course_raw, 0xFF
    )


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (_fix_payload(lon_raw=1_800_000_001), "latitude/longitude out of range"),
        (_fix_payload(lon_raw=-1_800_000_001), "latitude/longitude out of range"),
        (_fix_payload(lat_raw=-900_000_001), "latitude/longitude out of range"),
        (_fix_payload(course_raw=36000), "course 36000 out of range"),
        (_fix_payload(course_raw=0xFFFE), "course 65534 out of range"),
        (bytes.fromhex("14693c03c000" "650300"), "battery 101 out of range"),
        (bytes.fromhex("14693c03c000" "fe0300"), "battery 254 out of range"),
        (bytes.fromhex("00693c03c000"), "unsupported version 0"),
        (bytes.fromhex("f1693c03c000"), "unsupported version 15"),
        (bytes.fromhex("1069"), "payload shorter than the 6-byte header"),
        (bytes.fromhex("11693c03c000"), "length 6 does not match header (expected 23)"),
        (bytes.fromhex("10693c03c002" "0c003f02d50100" "00000000000000"), "segment duration 0"),
    ],
)
def test_other_protocol_rules(payload: bytes, message: str) -> None:
    with pytest.raises(DecodeError) as caught:
        decode_uplink(payload)
    assert message in str(caught.value)


def test_range_limits_are_inclusive() -> None:
    uplink = decode_uplink(_fix_payload(lat_raw=-900_000_000, lon_raw=1_800_000_000, course_raw=35999))
    assert uplink.fix is not None
    assert (uplink.fix.lat, uplink.fix.lon, uplink.fix.course_deg) == (-90.0, 180.0, 359.99)
    assert decode_uplink(bytes.fromhex("14693c03c000" "640300")).status == Status(100, 3, 0)


def test_decode_accepts_bytes_like_and_rejects_other_types() -> None:
    payload = bytes.fromhex(vectors()["uplinks"][0]["hex"])
    assert decode_uplink(bytearray(payload)) == decode_uplink(memoryview(payload))
    with pytest.raises(TypeError):
        decode_uplink(payload.hex())  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("uplink", "message"),
    [
        (Uplink(t0=-1), "t0 -1 out of range"),
        (Uplink(t0=2**32), "t0 4294967296 out of range"),
        (Uplink(t0=0, version=2), "unsupported version 2"),
        (Uplink(t0=0, segments=(Segment(1, 0.04, 1.0, 0.0),)), "segment 0 duration_s 0.04 out of range"),
        (Uplink(t0=0, segments=(Segment(256, 1.0, 1.0, 0.0),)), "segment 0 steps 256 out of range"),
        (Uplink(t0=0, segments=(Segment(1, 1.0, -0.01, 0.0),)), "amplitude_ms2 -0.01 out of range"),
        (Uplink(t0=0, segments=(Segment(1, 1.0, 1.0, 327.68),)), "dheading_deg 327.68 out of range"),
        (Uplink(t0=0, segments=(Segment(1, float("nan"), 1.0, 0.0),)), "must be finite"),
        (Uplink(t0=0, segments=(Segment(1, 1.0, float("inf"), 0.0),)), "must be finite"),
        (Uplink(t0=0, segments=(Segment(1, 1.0, 1.0, 0.0),) * 256), "segment count 256 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 90.00000006, 0.0, 0, 1.0, None, None)), "latitude 90.00000006 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 0.0, -181.0, 0, 1.0, None, None)), "longitude -181.0 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 0.0, 0.0, 0, 1.0, 359.996, None)), "course_deg 359.996 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 0.0, 0.0, 0, 1.0, None, 255)), "cacc_deg 255 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 0.0, 0.0, 40000, 1.0, None, None)), "alt_m 40000 out of range"),
        (Uplink(t0=0, fix=Fix(-0.1, 0.0, 0.0, 0, 1.0, None, None)), "fix offset_s -0.1 out of range"),
        (Uplink(t0=0, fix=Fix(0.0, 0.0, 0.0, 0, 655.36, None, None)), "hacc_m 655.36 out of range"),
        (Uplink(t0=0, status=Status(101, 1, 20)), "battery_pct 101 out of range"),
        (Uplink(t0=0, status=Status(50, 256, 20)), "firmware 256 out of range"),
        (Uplink(t0=0, status=Status(50, 1, -129)), "temperature_c -129 out of range"),
        (Uplink(t0=0, status=Status(50.0, 1, 20)), "battery_pct must be an integer"),  # type: ignore[arg-type]
    ],
)
def test_encode_rejects_unrepresentable(uplink: Uplink, message: str) -> None:
    with pytest.raises(EncodeError) as caught:
        encode_uplink(uplink)
    assert message in str(caught.value)


def test_encode_rounds_to_protocol_resolution() -> None:
    uplink = Uplink(t0=5, segments=(Segment(3, 1.26, 7.254, -0.004),))
    assert decode_uplink(encode_uplink(uplink)).segments == (Segment(3, 1.3, 7.25, -0.0),)


# ---------------------------------------------------------------------------------------------
# Downlinks
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("vector", vectors()["downlinks"], ids=lambda v: v["name"])
def test_downlink_vectors(vector: dict) -> None:
    commands = [command_from_json(c) for c in vector["commands"]]
    assert encode_downlink(commands).hex() == vector["hex"]
    decoded = decode_downlink(bytes.fromhex(vector["hex"]))
    assert decoded == commands and decoded.ignored_from is None and decoded.warnings == []
    assert [command_to_json(c) for c in decoded] == vector["commands"]


def test_downlink_records() -> None:
    payload = encode_downlink([GnssInterval(0), FixNow(), UplinkInterval(65535), Alert(AlertCode.EVACUATE)])
    assert payload == bytes.fromhex("010000" "02" "03ffff" "0403")
    assert decode_downlink(payload) == [GnssInterval(0), FixNow(), UplinkInterval(65535), Alert(3)]


def test_unknown_command_ignores_rest() -> None:
    decoded = decode_downlink(bytes.fromhex("0100f0" "09" "02"))
    assert decoded == [GnssInterval(240)]
    assert decoded.ignored_from == 3
    assert "unknown command 0x09 at byte 3" in decoded.warnings[0]


def test_truncated_command_ignores_rest() -> None:
    decoded = decode_downlink(bytes.fromhex("02" "0301"))
    assert decoded == [FixNow()]
    assert decoded.ignored_from == 1
    assert "truncated" in decoded.warnings[0]


def test_unknown_alert_code_kept_with_warning() -> None:
    decoded = decode_downlink(bytes.fromhex("0409"))
    assert decoded == [Alert(9)] and decoded.ignored_from is None
    assert "alert code 9" in decoded.warnings[0]


@pytest.mark.parametrize(
    ("commands", "message"),
    [
        ([], "at least one command"),
        ([GnssInterval(65536)], "gnss_interval seconds 65536 out of range"),
        ([UplinkInterval(-1)], "uplink_interval seconds -1 out of range"),
        ([Alert(5)], "alert code 5 unknown"),
        ([Alert(0)], "alert code 0 unknown"),
        (["fix_now"], "not a downlink command"),
    ],
)
def test_encode_downlink_rejects(commands: list, message: str) -> None:
    with pytest.raises(EncodeError) as caught:
        encode_downlink(commands)
    assert message in str(caught.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"cmd": "reboot"}, "unknown command 'reboot'"),
        ({"cmd": "gnss_interval"}, "needs 'seconds'"),
        ({"cmd": "alert", "code": True}, "alert code True unknown"),
        ({"cmd": "uplink_interval", "seconds": "60"}, "must be an integer"),
        ("fix_now", "must be an object"),
    ],
)
def test_command_from_json_rejects(data: object, message: str) -> None:
    with pytest.raises(EncodeError) as caught:
        command_from_json(data)  # type: ignore[arg-type]
    assert message in str(caught.value)


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------

segments = st.builds(
    Segment,
    steps=st.integers(0, 255),
    duration_s=st.integers(1, 0xFFFF).map(lambda raw: raw / 10),
    amplitude_ms2=st.integers(0, 0xFFFF).map(lambda raw: raw / 100),
    dheading_deg=st.integers(-0x8000, 0x7FFF).map(lambda raw: raw / 100),
)
fixes = st.builds(
    Fix,
    offset_s=st.integers(0, 0xFFFF).map(lambda raw: raw / 10),
    lat=st.integers(-900_000_000, 900_000_000).map(lambda raw: raw / 1e7),
    lon=st.integers(-1_800_000_000, 1_800_000_000).map(lambda raw: raw / 1e7),
    alt_m=st.integers(-0x8000, 0x7FFF),
    hacc_m=st.integers(0, 0xFFFF).map(lambda raw: raw / 100),
    course_deg=st.none() | st.integers(0, 35999).map(lambda raw: raw / 100),
    cacc_deg=st.none() | st.integers(0, 254),
)
statuses = st.builds(
    Status,
    battery_pct=st.none() | st.integers(0, 100),
    firmware=st.integers(0, 255),
    temperature_c=st.integers(-128, 127),
)
uplinks = st.builds(
    Uplink,
    t0=st.integers(0, 2**32 - 1),
    segments=st.lists(segments, max_size=12).map(tuple),
    fix=st.none() | fixes,
    status=st.none() | statuses,
    panic=st.booleans(),
    fix_failed=st.booleans(),
)


@given(st.binary(max_size=64))
@settings(max_examples=600, deadline=None)
def test_decoder_raises_only_decode_error(payload: bytes) -> None:
    try:
        uplink = decode_uplink(payload)
    except DecodeError:
        return
    assert encode_uplink(uplink) == payload  # any payload that decodes is reproduced exactly


@given(st.integers(0, 15), st.integers(0, 2**32 - 1), st.integers(0, 6), st.binary(max_size=80))
@settings(max_examples=600, deadline=None)
def test_well_framed_payloads_raise_only_decode_error(flags: int, t0: int, n_seg: int, tail: bytes) -> None:
    """Random bodies behind a valid version-1 header, so the field rules (not just the length
    check) see random input; the body is cut to the length the header implies."""
    header = 0x10 | flags
    length = 7 * n_seg + (17 if flags & 1 else 0) + (3 if flags & 4 else 0)
    payload = struct.pack(">BIB", header, t0, n_seg) + (tail * (length // max(len(tail), 1) + 1))[:length]
    try:
        uplink = decode_uplink(payload)
    except DecodeError:
        return
    assert encode_uplink(uplink) == payload


@given(uplinks)
@settings(max_examples=400, deadline=None)
def test_decode_encode_roundtrip(uplink: Uplink) -> None:
    payload = encode_uplink(uplink)
    assert decode_uplink(payload) == uplink
    assert encode_uplink(decode_uplink(payload)) == payload


@given(st.binary(max_size=32))
@settings(max_examples=400, deadline=None)
def test_downlink_decoder_total(data: bytes) -> None:
    decoded = decode_downlink(data)
    if decoded.ignored_from is None and not decoded.warnings:
        assert encode_downlink(decoded) == data if data else decoded == []
    else:
        prefix = data[: decoded.ignored_from] if decoded.ignored_from is not None else data
        assert decode_downlink(prefix) == decoded
