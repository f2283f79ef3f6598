"""badgetrack's service: FastAPI app, auth, REST, WebSocket, persistence, alerts and CLI."""
