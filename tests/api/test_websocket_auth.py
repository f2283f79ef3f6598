"""``authenticate_websocket``: header or ``?token=``, roles, and rejection before the handshake.

The live stream route is not part of this package; a minimal WebSocket route on a real app
(served on loopback) exercises the helper it uses.
"""

from __future__ import annotations

import asyncio

import websockets
from fastapi import WebSocket

from app.access.auth import authenticate_websocket
from app.api.app import create_app
from tests.api.conftest import INGEST_TOKEN, OPERATOR_TOKEN, make_settings
from tests.live_server import live_server


async def _attempt(url: str, headers: dict[str, str] | None = None) -> str:
    try:
        async with websockets.connect(url, additional_headers=headers) as connection:
            return str(await connection.recv())
    except websockets.InvalidStatus as error:
        return f"rejected {error.response.status_code}"


def test_websocket_tokens_and_roles(database_url: str) -> None:
    app = create_app(make_settings(database_url))

    @app.websocket("/ws-auth-probe")
    async def probe(websocket: WebSocket) -> None:
        principal = authenticate_websocket(websocket, "manager", "admin")
        await websocket.accept()
        await websocket.send_text(principal.role)
        await websocket.close()

    with live_server(app) as base_url:
        url = base_url.replace("http://", "ws://") + "/ws-auth-probe"

        async def run() -> list[str]:
            return [
                await _attempt(f"{url}?token={OPERATOR_TOKEN}"),
                await _attempt(url, {"Authorization": f"Bearer {OPERATOR_TOKEN}"}),
                await _attempt(f"{url}?token=bt_00000000_wrong"),
                await _attempt(url),
                await _attempt(f"{url}?token={INGEST_TOKEN}"),
            ]

        results = asyncio.run(run())
    assert results[:2] == ["operator", "operator"]
    assert all(result.startswith("rejected 4") for result in results[2:]), results


