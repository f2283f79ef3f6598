"""A stand-in for The Things Stack's downlink push endpoint (``tests.http_recorder``): it
answers like TTS does (200 with an empty JSON object, or the status it is told to answer, with
TTS's error body) and records every request it gets. It listens on loopback, which the downlink
push policy follows only where allowed: :data:`LOOPBACK_PUSH` (settings) or
:data:`LOOPBACK_PUSH_POLICY` (a sender's policy)."""

from __future__ import annotations

import base64
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from app.notify.push_policy import PushPolicy
from app.notify.webhooks.urlpolicy import UrlPolicy, parse_networks
from tests.http_recorder import Recorder, recording_server

LOOPBACK_PUSH = {"BADGETRACK_WEBHOOK_ALLOW_NETWORKS": "127.0.0.0/8"}
LOOPBACK_PUSH_POLICY = PushPolicy(addresses=UrlPolicy(parse_networks(["127.0.0.0/8"])))


@contextmanager
def tts_push_endpoint() -> Iterator[Recorder]:
    with recording_server(error_body=b'{"code": 7, "message": "no rights"}') as recorder:
        yield recorder


@dataclass(frozen=True)
class PushedDownlink:
    """One downlink the endpoint received, as TTS would queue it."""

    device: str  # the device segment of the push path (the badges here use their DevEUI)
    f_port: int
    payload: bytes
    api_key: str  # the bearer token of the push (the webhook's X-Downlink-Apikey)
    batch: int  # how many downlinks its request carried


def pushed_downlinks(recorder: Recorder) -> list[PushedDownlink]:
    """Every downlink received so far, in arrival order."""
    out = []
    for request in recorder.requests:
        downlinks = request.json()["downlinks"]
        device = request.path.split("/devices/")[1].split("/")[0]
        api_key = request.headers["authorization"].removeprefix("Bearer ")
        out.extend(PushedDownlink(device, item["f_port"], base64.b64decode(item["frm_payload"]), api_key,
                                  len(downlinks)) for item in downlinks)
    return out
