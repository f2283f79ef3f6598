"""The rules The Things Network device repository imposes on a codec file, as a JSON Schema.

The device repository (github.com/TheThingsNetwork/lorawan-devices) validates every vendor's
codec YAML with ``bin/validate.js`` against the ``endDevicePayloadCodec`` definition of its
``schema.json`` (draft-07, compiled by Ajv), then runs every example through the codec and
compares the result with the example's ``output`` by deep equality. This module restates the
rules of that definition which apply to a codec file, so the suite can check
``ingest/formatter/badge-codec.yaml`` without the repository:

- only ``uplinkDecoder``, ``downlinkEncoder`` and ``downlinkDecoder`` at the top level;
- each names a lower-case local ``.js`` file (``fileName``, required) and may list ``examples``,
  each with a required ``input`` and ``output`` and an optional string ``description``;
- a decoder's input has ``bytes`` (the FRMPayload: 1 to 256 integers 0..255, so an empty payload
  cannot be an example) and ``fPort`` (1..255), both required, and may have a ``state`` object;
- an encoder's input has a ``data`` object (required);
- an output may have ``warnings`` and ``errors`` (lists of strings) and ``state``; a decoder's
  output needs ``data`` (an object) and an encoder's output needs ``bytes`` (an FRMPayload) and
  may have ``fPort`` (1..255), unless the output carries a non-empty ``errors`` list;
- an uplink decoder's example may carry a ``normalizedOutput`` (checked here only for the shape
  of a script output: its ``data`` follows the repository's separate normalized-payload schema,
  which the badge codec does not use).
"""

from __future__ import annotations

from typing import Any, Final

_LOCAL_JS_FILE: Final = {
    "type": "string",
    "allOf": [
        {"pattern": r"^(([a-z0-9-]+\/)+)?([a-z0-9_-]+\.)+[a-z0-9]{1,}$"},
        {"pattern": r"\.js$"},
    ],
}
_FRM_PAYLOAD: Final = {
    "type": "array",
    "minItems": 1,
    "maxItems": 256,
    "items": {"type": "integer", "minimum": 0, "maximum": 255},
}
_APPLICATION_F_PORT: Final = {"type": "integer", "minimum": 1, "maximum": 255}
_STRINGS: Final = {"type": "array", "items": {"type": "string"}}
_SCRIPT_OUTPUT: Final = {
    "type": "object",
    "properties": {"warnings": _STRINGS, "errors": _STRINGS, "state": {"type": "object"}},
}


def _unless_errors(required: str) -> dict[str, Any]:
    """``required`` must be present when ``errors`` is absent or empty (the schema's if/then)."""
    return {
        "if": {"type": "object", "properties": {"errors": {"type": "array", "maxItems": 0}}},
        "then": {"type": "object", "required": [required]},
    }


_DECODE_INPUT: Final = {
    "type": "object",
    "properties": {"bytes": _FRM_PAYLOAD, "fPort": _APPLICATION_F_PORT, "state": {"type": "object"}},
    "required": ["bytes", "fPort"],
}
_DECODE_OUTPUT: Final = {
    "allOf": [_SCRIPT_OUTPUT, {"properties": {"data": {"type": "object"}}}, _unless_errors("data")]
}
_ENCODE_INPUT: Final = {
    "type": "object",
    "properties": {"data": {"type": "object"}, "state": {"type": "object"}},
    "required": ["data"],
}
_ENCODE_OUTPUT: Final = {
    "allOf": [
        _SCRIPT_OUTPUT,
        {"properties": {"bytes": _FRM_PAYLOAD, "fPort": _APPLICATION_F_PORT}},
        _unless_errors("bytes"),
    ]
}


def _script(example_properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": {
            "fileName": _LOCAL_JS_FILE,
            "examples": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"description": {"type": "string"}, **example_properties},
                    "required": ["input", "output"],
                },
            },
        },
        "required": ["fileName"],
    }


CODEC_FILE_SCHEMA: Final = {
    "$schema": "http://json-schema.org/draft-07/schema#",
    "title": "The Things Network device repository: endDevicePayloadCodec (codec file rules)",
    "type": "object",
    "properties": {
        "uplinkDecoder": _script(
            {"input": _DECODE_INPUT, "output": _DECODE_OUTPUT, "normalizedOutput": _SCRIPT_OUTPUT}
        ),
        "downlinkEncoder": _script({"input": _ENCODE_INPUT, "output": _ENCODE_OUTPUT}),
        "downlinkDecoder": _script({"input": _DECODE_INPUT, "output": _DECODE_OUTPUT}),
    },
    "additionalProperties": False,
}
