"""JSON as RFC 8259 defines it, and only what the database can store.

Python's :func:`json.loads` accepts ``NaN``/``Infinity`` (not JSON; PostgreSQL's jsonb refuses
them, and a float field that takes them poisons a geometry or a duration) and decodes a lone
``\\ud800`` escape into a str that no UTF-8 encoder (the drivers, the response renderer) can
encode, and ``\\u0000``, which PostgreSQL text cannot hold. A request body is refused whole on
any of them, with a reason and the place (``path``) but never the value, since the value is
exactly what cannot be printed.
"""

from __future__ import annotations

import json
import re
from typing import Any

Path = tuple[str | int, ...]


class JsonRefused(ValueError):
    """Why a body is not acceptable JSON, and where (keys and indexes from the top)."""

    def __init__(self, reason: str, path: Path = ()) -> None:
        super().__init__(reason)
        self.reason = reason
        self.path = path


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


_UNSTORABLE = re.compile("[\x00\ud800-\udfff]")


def _unstorable(text: str) -> str | None:
    found = _UNSTORABLE.search(text)
    if found is None:
        return None
    return "a NUL control character" if found.group() == "\x00" else "an unpaired surrogate"


def _check_strings(value: Any) -> None:
    """Every key and string in ``value`` storable, else JsonRefused naming the first that is not
    (iterative: a body nested as deep as the parser allows must not overflow the stack here)."""
    stack: list[tuple[Any, Path]] = [(value, ())]
    while stack:
        item, path = stack.pop()
        if isinstance(item, str):
            problem = _unstorable(item)
            if problem is not None:
                raise JsonRefused(f"contains {problem}", path)
        elif isinstance(item, dict):
            for key, child in item.items():
                problem = _unstorable(key)
                if problem is not None:
                    raise JsonRefused(f"has a key that contains {problem}", path)
                stack.append((child, (*path, key)))
        elif isinstance(item, list):
            stack.extend((child, (*path, index)) for index, child in enumerate(item))


def loads_strict(data: bytes | str) -> Any:
    """The decoded JSON, or JsonRefused: not JSON, NaN/Infinity, too deep, NUL or lone surrogates."""
    try:
        value = json.loads(data, parse_constant=_reject_constant)
    except RecursionError:
        raise JsonRefused("is not JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise JsonRefused(f"is not JSON: {exc}") from None
    if isinstance(data, str) or b"\\u" in data or b"\x00" in data or b"\xed" in data:
        # In UTF-8 bytes, a NUL or a surrogate can only come from a backslash-u escape (the parser
        # refuses raw control characters) or from a surrogate's own UTF-8 form, which starts with
        # 0xED (json.loads decodes bytes with "surrogatepass"); other encodings (UTF-16/32, which
        # json.loads detects) have NUL bytes. Only bodies with none of these skip the walk.
        _check_strings(value)
    return value
