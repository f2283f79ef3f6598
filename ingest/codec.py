"""Smart Badge payload codec, protocol v1 (``/work/shared/protocol/badge-uplink-v1.md``).

Uplinks (fPort 1) decode to the domain records of :mod:`fusion.uplink`; downlinks (fPort 2) are
sequences of commands. The decoder is strict: a payload that breaks a rule of the protocol is
rejected with a :class:`DecodeError` whose message names the rule, never guessed at, because a
wrong guess would feed a plausible but false motion segment into the filter.

Fixed-point fields are converted with a single division by a power of ten (``raw / 10``,
``raw / 100``, ``raw / 1e7``): the result is the double nearest to the exact decimal value, so it
equals the float a JSON reader makes of the same decimal (the shared vectors) and
``round(value * scale)`` recovers ``raw`` exactly. Hence ``encode_uplink(decode_uplink(x)) == x``
for every valid ``x`` and ``decode_uplink(encode_uplink(r)) == r`` for every record on the
protocol's grid.

The same codec exists in JavaScript for the network servers' payload formatters
(``ingest/formatter/badge.js``); both produce the same error texts, and a test compares them.
"""

from __future__ import annotations

import enum
import logging
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeAlias

from fusion.uplink import (
    FIX_SIZE,
    HEADER_SIZE,
    SEGMENT_SIZE,
    STATUS_SIZE,
    Fix,
    Segment,
    Status,
    Uplink,
    payload_size,
)

logger = logging.getLogger(__name__)

PROTOCOL_VERSION: Final = 1
UPLINK_F_PORT: Final = 1
DOWNLINK_F_PORT: Final = 2

FLAG_GNSS: Final = 0x01  # G: GNSS fix block present
FLAG_PANIC: Final = 0x02  # A: panic button pressed since the last uplink
FLAG_STATUS: Final = 0x04  # S: status block present
FLAG_FIX_FAILED: Final = 0x08  # F: a fix was attempted and failed since the last uplink

COURSE_UNAVAILABLE: Final = 0xFFFF
CACC_UNAVAILABLE: Final = 0xFF
BATTERY_UNKNOWN: Final = 0xFF
MAX_COURSE_RAW: Final = 35999  # 0.01 degree
MAX_LAT_RAW: Final = 900_000_000  # 1e-7 degree
MAX_LON_RAW: Final = 1_800_000_000

_HEADER = struct.Struct(">BIB")  # header byte, t0, n_seg
_SEGMENT = struct.Struct(">BHHh")  # steps, duration (0.1 s), amplitude (0.01 m/s2), dheading (0.01 deg)
_FIX = struct.Struct(">HiihHHB")  # offset, lat, lon, alt, hacc, course, cacc
_STATUS = struct.Struct(">BBb")  # battery, firmware, temperature

assert (_HEADER.size, _SEGMENT.size, _FIX.size, _STATUS.size) == (
    HEADER_SIZE,
    SEGMENT_SIZE,
    FIX_SIZE,
    STATUS_SIZE,
)


class DecodeError(ValueError):
    """The payload breaks a rule of the protocol; the message says which."""


class EncodeError(ValueError):
    """A record or command cannot be represented in the protocol; the message says why."""


# --------------------------------------------------------------------------------------------
# Uplink
# --------------------------------------------------------------------------------------------


def expected_uplink_length(header: int, n_seg: int) -> int:
    """Payload length implied by the header flags and the segment count: 6 + 7n + 17G + 3S."""
    return payload_size(n_seg, bool(header & FLAG_GNSS), bool(header & FLAG_STATUS))


def decode_uplink(payload: bytes | bytearray | memoryview) -> Uplink:
    """Decode one fPort-1 payload; raise :class:`DecodeError` naming the broken rule.

    Checks run in the order of the vectors: header length, version, total length, then the
    field rules (segment duration, latitude/longitude, course, battery) in byte order.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"payload must be bytes, not {type(payload).__name__}")
    data = bytes(payload)
    if len(data) < HEADER_SIZE:
        raise DecodeError(
            f"payload shorter than the 6-byte header ({len(data)} bytes)"
        )
    header, t0, n_seg = _HEADER.unpack_from(data, 0)
    version = header >> 4
    if version != PROTOCOL_VERSION:
        raise DecodeError(f"unsupported version {version} (expected {PROTOCOL_VERSION})")
    expected = expected_uplink_length(header, n_seg)
    if len(data) != expected:
        raise DecodeError(f"length {len(data)} does not match header (expected {expected})")

    offset = HEADER_SIZE
    segments: list[Segment] = []
    for index in range(n_seg):
        steps, duration_raw, amplitude_raw, dheading_raw = _SEGMENT.unpack_from(data, offset)
        offset += SEGMENT_SIZE
        if duration_raw == 0:
            raise DecodeError(f"segment duration 0 (segment {index})")
        segments.append(
            Segment(
                steps=steps,
                duration_s=duration_raw / 10,
                amplitude_ms2=amplitude_raw / 100,
                dheading_deg=dheading_raw / 100,
            )
        )

    fix: Fix | None = None
    if header & FLAG_GNSS:
        offset_raw, lat_raw, lon_raw, alt_m, hacc_cm, course_raw, cacc_raw = _FIX.unpack_from(
            data, offset
        )
        offset += FIX_SIZE
        if abs(lat_raw) > MAX_LAT_RAW or abs(lon_raw) > MAX_LON_RAW:
            raise DecodeError(
                f"latitude/longitude out of range ({_degrees_text(lat_raw)}, "
                f"{_degrees_text(lon_raw)})"
            )
        if course_raw > MAX_COURSE_RAW and course_raw != COURSE_UNAVAILABLE:
            raise DecodeError(
                f"course {course_raw} out of range (0..{MAX_COURSE_RAW}, or 0xFFFF = unavailable)"
            )
        fix = Fix(
            offset_s=offset_raw / 10,
            lat=lat_raw / 1e7,
            lon=lon_raw / 1e7,
            alt_m=alt_m,
            hacc_m=hacc_cm / 100,
            course_deg=None if course_raw == COURSE_UNAVAILABLE else course_raw / 100,
            cacc_deg=None if cacc_raw == CACC_UNAVAILABLE else cacc_raw,
        )

    status: Status | None = None
    if header & FLAG_STATUS:
        battery_raw, firmware, temperature_c = _STATUS.unpack_from(data, offset)
        offset += STATUS_SIZE
        if battery_raw > 100 and battery_raw != BATTERY_UNKNOWN:
            raise DecodeError(
                f"battery {battery_raw} out of range (0..100 %, or 0xFF = unknown)"
            )
        status = Status(
            battery_pct=None if battery_raw == BATTERY_UNKNOWN else battery_raw,
            firmware=firmware,
            temperature_c=temperature_c,
        )

    return Uplink(
        t0=t0,
        segments=tuple(segments),
        fix=fix,
        status=status,
        panic=bool(header & FLAG_PANIC),
        fix_failed=bool(header & FLAG_FIX_FAILED),
        version=version,
    )


def _degrees_text(raw: int) -> str:
    """1e-7-degree fixed point as exact decimal text, formatted the same way by badge.js."""
    sign = "-" if raw < 0 else ""
    whole, fraction = divmod(abs(raw), 10_000_000)
    return f"{sign}{whole}.{fraction:07d}"


def _fixed(value: float, scale: int | float, low: int, high: int, name: str) -> int:
    """``round(value * scale)`` checked to lie in ``[low, high]`` (the field's raw range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EncodeError(f"{name} must be a number, not {type(value).__name__}")
    if not math.isfinite(value):
        raise EncodeError(f"{name} must be finite, not {value}")
    raw = round(value * scale)
    if not low <= raw <= high:
        raise EncodeError(
            f"{name} {value} out of range ({low / scale:g}..{high / scale:g})"
        )
    return raw


def _integer(value: int, low: int, high: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise EncodeError(f"{name} must be an integer, not {type(value).__name__}")
    if not low <= value <= high:
        raise EncodeError(f"{name} {value} out of range ({low}..{high})")
    return value


def encode_uplink(uplink: Uplink) -> bytes:
    """Exact inverse of :func:`decode_uplink`; raise :class:`EncodeError` for unencodable values.

    Floats are rounded to the protocol's resolution (0.1 s, 0.01 m/s², 0.01°, 1e-7°, cm), so a
    record off the grid encodes to the nearest representable one.
    """
    if uplink.version != PROTOCOL_VERSION:
        raise EncodeError(f"unsupported version {uplink.version} (expected {PROTOCOL_VERSION})")
    header = PROTOCOL_VERSION << 4
    if uplink.fix is not None:
        header |= FLAG_GNSS
    if uplink.panic:
        header |= FLAG_PANIC
    if uplink.status is not None:
        header |= FLAG_STATUS
    if uplink.fix_failed:
        header |= FLAG_FIX_FAILED
    n_seg = _integer(len(uplink.segments), 0, 255, "segment count")
    parts = [_HEADER.pack(header, _integer(uplink.t0, 0, 0xFFFF_FFFF, "t0"), n_seg)]
    for index, segment in enumerate(uplink.segments):
        parts.append(
            _SEGMENT.pack(
                _integer(segment.steps, 0, 255, f"segment {index} steps"),
                _fixed(segment.duration_s, 10, 1, 0xFFFF, f"segment {index} duration_s"),
                _fixed(segment.amplitude_ms2, 100, 0, 0xFFFF, f"segment {index} amplitude_ms2"),
                _fixed(segment.dheading_deg, 100, -0x8000, 0x7FFF, f"segment {index} dheading_deg"),
            )
        )
    fix = uplink.fix
    if fix is not None:
        course_raw = (
            COURSE_UNAVAILABLE
            if fix.course_deg is None
            else _fixed(fix.course_deg, 100, 0, MAX_COURSE_RAW, "course_deg")
        )
        cacc_raw = (
            CACC_UNAVAILABLE
            if fix.cacc_deg is None
            else _integer(fix.cacc_deg, 0, CACC_UNAVAILABLE - 1, "cacc_deg")
        )
        parts.append(
            _FIX.pack(
                _fixed(fix.offset_s, 10, 0, 0xFFFF, "fix offset_s"),
                _fixed(fix.lat, 10_000_000, -MAX_LAT_RAW, MAX_LAT_RAW, "latitude"),
                _fixed(fix.lon, 10_000_000, -MAX_LON_RAW, MAX_LON_RAW, "longitude"),
                _integer(fix.alt_m, -0x8000, 0x7FFF, "alt_m"),
                _fixed(fix.hacc_m, 100, 0, 0xFFFF, "hacc_m"),
                course_raw,
                cacc_raw,
            )
        )
    status = uplink.status
    if status is not None:
        battery_raw = (
            BATTERY_UNKNOWN
            if status.battery_pct is None
            else _integer(status.battery_pct, 0, 100, "battery_pct")
        )
        parts.append(
            _STATUS.pack(
                battery_raw,
                _integer(status.firmware, 0, 255, "firmware"),
                _integer(status.temperature_c, -128, 127, "temperature_c"),
            )
        )
    return b"".join(parts)


def uplink_to_json(uplink: Uplink) -> dict[str, Any]:
    """The record as a JSON-safe dict, shaped like ``vectors.json`` "decoded" (and badge.js)."""
    fix = uplink.fix
    status = uplink.status
    return {
        "version": uplink.version,
        "t0": uplink.t0,
        "panic": uplink.panic,
        "fix_failed": uplink.fix_failed,
        "segments": [
            {
                "steps": s.steps,
                "duration_s": s.duration_s,
                "amplitude_ms2": s.amplitude_ms2,
                "dheading_deg": s.dheading_deg,
            }
            for s in uplink.segments
        ],
        "fix": None
        if fix is None
        else {
            "offset_s": fix.offset_s,
            "lat": fix.lat,
            "lon": fix.lon,
            "alt_m": fix.alt_m,
            "hacc_m": fix.hacc_m,
            "course_deg": fix.course_deg,
            "cacc_deg": fix.cacc_deg,
        },
        "status": None
        if status is None
        else {
            "battery_pct": status.battery_pct,
            "firmware": status.firmware,
            "temperature_c": status.temperature_c,
        },
    }


def uplink_from_json(data: Mapping[str, Any]) -> Uplink:
    """Inverse of :func:`uplink_to_json` (no range checks: :func:`encode_uplink` does those)."""
    fix = data.get("fix")
    status = data.get("status")
    return Uplink(
        t0=data["t0"],
        segments=tuple(
            Segment(
                steps=s["steps"],
                duration_s=s["duration_s"],
                amplitude_ms2=s["amplitude_ms2"],
                dheading_deg=s["dheading_deg"],
            )
            for s in data.get("segments", ())
        ),
        fix=None
        if fix is None
        else Fix(
            offset_s=fix["offset_s"],
            lat=fix["lat"],
            lon=fix["lon"],
            alt_m=fix["alt_m"],
            hacc_m=fix["hacc_m"],
            course_deg=fix.get("course_deg"),
            cacc_deg=fix.get("cacc_deg"),
        ),
        status=None
        if status is None
        else Status(
            battery_pct=status.get("battery_pct"),
            firmware=status["firmware"],
            temperature_c=status["temperature_c"],
        ),
        panic=bool(data.get("panic", False)),
        fix_failed=bool(data.get("fix_failed", False)),
        version=data.get("version", PROTOCOL_VERSION),
    )


# --------------------------------------------------------------------------------------------
# Downlink
# --------------------------------------------------------------------------------------------


class AlertCode(enum.IntEnum):
    """What the badge shows the wearer (buzzer + display) on an alert command."""

    RESTRICTED_ZONE = 1  # entered a restricted zone
    LEFT_PERMITTED_AREA = 2
    EVACUATE = 3
    PANIC_ACKNOWLEDGED = 4


@dataclass(frozen=True, slots=True)
class GnssInterval:
    """0x01: set the GNSS fix interval; 0 = GNSS off except on request."""

    seconds: int


@dataclass(frozen=True, slots=True)
class FixNow:
    """0x02: take a GNSS fix now and send it with the next uplink."""


@dataclass(frozen=True, slots=True)
class UplinkInterval:
    """0x03: set the uplink interval."""

    seconds: int


@dataclass(frozen=True, slots=True)
class Alert:
    """0x04: alert the wearer. ``code`` is an :class:`AlertCode`, or a plain int when decoding
    a code this backend does not know (the badge firmware may know more codes than we do)."""

    code: AlertCode | int


Command: TypeAlias = GnssInterval | FixNow | UplinkInterval | Alert

_ALERT_CODES: Final = frozenset(int(code) for code in AlertCode)


def _is_alert_code(code: object) -> bool:
    return isinstance(code, int) and not isinstance(code, bool) and code in _ALERT_CODES

CMD_GNSS_INTERVAL: Final = 0x01
CMD_FIX_NOW: Final = 0x02
CMD_UPLINK_INTERVAL: Final = 0x03
CMD_ALERT: Final = 0x04

# command byte -> number of argument bytes
_ARGUMENT_SIZE: Final[dict[int, int]] = {
    CMD_GNSS_INTERVAL: 2,
    CMD_FIX_NOW: 0,
    CMD_UPLINK_INTERVAL: 2,
    CMD_ALERT: 1,
}


class DownlinkCommands(list[Command]):
    """The commands a badge executes from a downlink, plus what it ignores.

    A badge stops at the first command byte it does not know (or whose arguments are cut short)
    and ignores the rest of the downlink. ``ignored_from`` is the byte index where that happened
    (``None`` when the whole downlink was understood); ``warnings`` says why, and also notes
    alert codes this backend does not know.
    """

    ignored_from: int | None
    warnings: list[str]

    def __init__(
        self,
        commands: Iterable[Command] = (),
        *,
        ignored_from: int | None = None,
        warnings: Iterable[str] = (),
    ) -> None:
        super().__init__(commands)
        self.ignored_from = ignored_from
        self.warnings = list(warnings)


def encode_downlink(commands: Iterable[Command]) -> bytes:
    """Bytes for fPort 2; raise :class:`EncodeError` for an empty list or out-of-range values."""
    parts: list[bytes] = []
    for index, command in enumerate(commands):
        if isinstance(command, GnssInterval):
            seconds = _integer(command.seconds, 0, 0xFFFF, f"command {index} gnss_interval seconds")
            parts.append(struct.pack(">BH", CMD_GNSS_INTERVAL, seconds))
        elif isinstance(command, FixNow):
            parts.append(bytes((CMD_FIX_NOW,)))
        elif isinstance(command, UplinkInterval):
            seconds = _integer(
                command.seconds, 0, 0xFFFF, f"command {index} uplink_interval seconds"
            )
            parts.append(struct.pack(">BH", CMD_UPLINK_INTERVAL, seconds))
        elif isinstance(command, Alert):
            code = command.code
            if not _is_alert_code(code):
                raise EncodeError(f"command {index} alert code {code!r} unknown (1..{max(_ALERT_CODES)})")
            parts.append(struct.pack(">BB", CMD_ALERT, int(code)))
        else:
            raise EncodeError(f"command {index}: not a downlink command: {command!r}")
    if not parts:
        raise EncodeError("a downlink needs at least one command")
    return b"".join(parts)


def decode_downlink(data: bytes | bytearray | memoryview) -> DownlinkCommands:
    """The commands of an fPort-2 payload as the badge reads them (see :class:`DownlinkCommands`).

    Never raises on content: the badge's own rule (stop at an unknown byte) defines the meaning
    of every byte string.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"downlink must be bytes, not {type(data).__name__}")
    raw = bytes(data)
    commands: list[Command] = []
    warnings: list[str] = []
    position = 0
    while position < len(raw):
        command_byte = raw[position]
        size = _ARGUMENT_SIZE.get(command_byte)
        if size is None:
            warnings.append(
                f"unknown command 0x{command_byte:02x} at byte {position}: "
                f"the badge ignores the downlink from there on"
            )
            return DownlinkCommands(commands, ignored_from=position, warnings=warnings)
        if position + 1 + size > len(raw):
            warnings.append(
                f"command 0x{command_byte:02x} at byte {position} truncated "
                f"(needs {size} argument bytes, {len(raw) - position - 1} left): "
                f"the badge ignores the downlink from there on"
            )
            return DownlinkCommands(commands, ignored_from=position, warnings=warnings)
        argument = raw[position + 1 : position + 1 + size]
        if command_byte == CMD_GNSS_INTERVAL:
            commands.append(GnssInterval(int.from_bytes(argument, "big")))
        elif command_byte == CMD_FIX_NOW:
            commands.append(FixNow())
        elif command_byte == CMD_UPLINK_INTERVAL:
            commands.append(UplinkInterval(int.from_bytes(argument, "big")))
        else:
            code = argument[0]
            if _is_alert_code(code):
                commands.append(Alert(AlertCode(code)))
            else:
                warnings.append(f"alert code {code} at byte {position} unknown to the backend")
                commands.append(Alert(code))
        position += 1 + size
    if warnings:
        logger.debug(
            "downlink decoded with warnings", extra={"payload_hex": raw.hex(), "warnings": "; ".join(warnings)}
        )
    return DownlinkCommands(commands, warnings=warnings)


_COMMAND_NAMES: Final[dict[type, str]] = {
    GnssInterval: "gnss_interval",
    FixNow: "fix_now",
    UplinkInterval: "uplink_interval",
    Alert: "alert",
}


def command_to_json(command: Command) -> dict[str, Any]:
    """``{"cmd": "gnss_interval", "seconds": 240}`` etc., the shape of ``vectors.json``."""
    name = _COMMAND_NAMES.get(type(command))
    if name is None:
        raise EncodeError(f"not a downlink command: {command!r}")
    if isinstance(command, (GnssInterval, UplinkInterval)):
        return {"cmd": name, "seconds": command.seconds}
    if isinstance(command, Alert):
        return {"cmd": name, "code": int(command.code)}
    return {"cmd": name}


def command_from_json(data: Mapping[str, Any]) -> Command:
    """Inverse of :func:`command_to_json`; raise :class:`EncodeError` for a malformed command."""
    if not isinstance(data, Mapping):
        raise EncodeError(f"a command must be an object, not {type(data).__name__}")
    name = data.get("cmd")
    try:
        if name == "gnss_interval":
            return GnssInterval(_integer(data["seconds"], 0, 0xFFFF, "gnss_interval seconds"))
        if name == "fix_now":
            return FixNow()
        if name == "uplink_interval":
            return UplinkInterval(_integer(data["seconds"], 0, 0xFFFF, "uplink_interval seconds"))
        if name == "alert":
            code = data["code"]
            if not _is_alert_code(code):
                raise EncodeError(f"alert code {code!r} unknown (1..{max(_ALERT_CODES)})")
            return Alert(AlertCode(code))
    except KeyError as missing:
        raise EncodeError(f"command {name!r} needs {missing.args[0]!r}") from None
    raise EncodeError(f"unknown command {name!r}")
