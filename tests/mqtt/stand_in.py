"""A stand-in for The Things Stack's downlink push endpoint (``tests.http_recorder``): it
answers like TTS does (200 with an empty JSON object, or the status it is told to answer, with
TTS's error body) and records every request it gets."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from tests.http_recorder import Recorder, recording_server


@contextmanager
def tts_push_endpoint() -> Iterator[Recorder]:
    with recording_server(error_body=b'{"code": 7, "message": "no rights"}') as recorder:
        yield recorder
