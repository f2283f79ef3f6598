"""``loads_strict`` on bytes: the walk over every string is skipped only where nothing unstorable
can be (UTF-8 without a backslash-u escape or a NUL byte); every way in for a NUL or a lone
surrogate is still refused."""

from __future__ import annotations

import json

import pytest

from app.common.strict_json import JsonRefused, loads_strict

CLEAN = {"end_device_ids": {"dev_eui": "0004A30B001C0530"}, "frm_payload": "FWk8A8ACDAA/", "n": [1, 2.5, None],
         "name": "Jo\u00e3o \u2603 \U0001f600"}


def test_a_clean_body_decodes_as_json_does() -> None:
    data = json.dumps(CLEAN, ensure_ascii=False).encode()
    assert b"\\u" not in data
    assert loads_strict(data) == json.loads(data) == CLEAN
    assert loads_strict(json.dumps(CLEAN).encode()) == CLEAN  # escaped non-ASCII: walked, accepted


@pytest.mark.parametrize("text, reason", [
    ('{"a": "x\\u0000"}', "NUL"),
    ('{"a": ["\\ud800"]}', "surrogate"),
    ('{"\\udfff": 1}', "surrogate"),
    ('{"a": {"b": "\\uDBFF"}}', "surrogate"),
])
@pytest.mark.parametrize("encoding", ["utf-8", "utf-16", "utf-16-le", "utf-32"])
def test_escaped_nul_and_surrogates_are_refused_in_every_encoding(text: str, reason: str, encoding: str) -> None:
    with pytest.raises(JsonRefused, match=reason):
        loads_strict(text.encode(encoding))


@pytest.mark.parametrize("data", [
    b'{"a": "x\x00y"}',  # a raw control character
    b'{"a": "\xed\xa0\x80"}',  # a surrogate encoded in UTF-8 (CESU-8)
    b'{"a": NaN}',
])
def test_raw_nul_surrogate_and_nan_bytes_are_refused(data: bytes) -> None:
    with pytest.raises(JsonRefused):
        loads_strict(data)


def test_a_str_is_always_walked() -> None:
    with pytest.raises(JsonRefused, match="surrogate"):
        loads_strict('{"a": "\ud800"}')
