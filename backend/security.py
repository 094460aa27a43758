"""Edges of the service: the request-body size limit and the API token on mutating routes."""

from __future__ import annotations

import secrets

from fastapi import HTTPException, Request
from starlette.types import ASGIApp, Receive, Scope, Send


class BodySizeLimit:
    """Answer 413 to bodies over `max_bytes`, by Content-Length or while streaming, before any
    route sees them (so nothing is written for a request that is refused)."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await self._refuse(send)
        received = 0

        async def limited() -> dict:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise _TooLarge()
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = f'{{"detail": "request body larger than {self.max_bytes} bytes"}}'.encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def require_token(request: Request) -> None:
    """A dependency of every mutating route: when the service has a token, the request must carry it."""
    token = request.app.state.settings.api_token
    if not token:
        return
    given = request.headers.get("authorization", "")
    if not given.startswith("Bearer ") or not secrets.compare_digest(given[7:].encode(), token.encode()):
        raise HTTPException(status_code=401, detail="missing or wrong API token (send Authorization: Bearer <token>)")
