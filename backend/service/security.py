"""Edges of the service: the request-body size limit, the headers every response carries, and the
API token on mutating routes."""

from __future__ import annotations

import secrets

from fastapi import HTTPException, Request
from starlette.types import ASGIApp, Receive, Scope, Send


class BodySizeLimit:
    """Answer 413 to bodies over `max_bytes`, by Content-Length or while streaming, before any
    route sees them (so nothing is written for a request that is refused). The body is read in
    full here and handed on: a route's own body reader turns any error inside it into a 400."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await self._refuse(send)
        chunks, received = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunks.append(message.get("body", b""))
            received += len(chunks[-1])
            if received > self.max_bytes:
                return await self._refuse(send)
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay() -> dict:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send) -> None:
        # Connection: close, so the server stops reading the rest of a body it has refused (an
        # endless chunked one would be read for as long as it is sent)
        body = f'{{"detail": "request body larger than {self.max_bytes} bytes"}}'.encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


# Every response: no content sniffing (a JSON 422 is never run as a page), and a content security
# policy that lets the pages load only their own scripts and styles, frames and images from this
# server (and the viewer's frame, a port of its own on the same host), data: images (the frames).
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (
        b"content-security-policy",
        b"default-src 'self'; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; "
        b"script-src 'self' 'unsafe-inline'; frame-src *; connect-src 'self' ws: wss:; "
        b"object-src 'none'; base-uri 'self'",
    ),
]


class SecurityHeaders:
    """Adds SECURITY_HEADERS to every HTTP response that does not set them itself."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                message = {
                    **message,
                    "headers": [
                        *message.get("headers", []),
                        *[(k, v) for k, v in SECURITY_HEADERS if k not in present],
                    ],
                }
            await send(message)

        await self.app(scope, receive, with_headers)


def require_token(request: Request) -> None:
    """A dependency of every mutating route: when the service has a token, the request must carry it."""
    token = request.app.state.settings.api_token
    if not token:
        return
    given = request.headers.get("authorization", "")
    if not given.startswith("Bearer ") or not secrets.compare_digest(given[7:].encode(), token.encode()):
        raise HTTPException(
            status_code=401, detail="missing or wrong API token (send Authorization: Bearer <token>)"
        )
