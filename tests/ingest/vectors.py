"""The protocol vectors and network-server examples the ingest tests run against.

The repository carries copies (``ingest/formatter/vectors.json``, ``tests/ingest/data/``) so the
suite runs on a fresh machine; ``test_vendored_copies_match_shared`` checks they still equal the
shared originals wherever those exist.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
VECTORS_PATH = REPO / "ingest" / "formatter" / "vectors.json"
EXAMPLES_DIR = Path(__file__).resolve().parent / "data"
SHARED_DIR = REPO.parent / "shared"


@cache
def vectors() -> dict[str, Any]:
    return json.loads(VECTORS_PATH.read_text())


def example(name: str) -> dict[str, Any]:
    return json.loads((EXAMPLES_DIR / name).read_text())
