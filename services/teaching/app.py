"""The station's web side: one page, its script and style, and one websocket, all behind a token.

Every HTTP request and the websocket handshake must carry ``?token=<the station's token>``;
a wrong or missing token gets 403 and nothing else (no page, no script, no API docs)::

    app = create_app(station)     # station: a services.teaching.station.TeachingStation
    uvicorn.run(app, host="127.0.0.1", port=8765)
    # http://127.0.0.1:8765/?token=...   the page; ws://127.0.0.1:8765/ws?token=... its socket

The page is plain HTML, JS and CSS from ``static/``, no build step. Responses say
``no-store`` and ``no-referrer`` so the token stays out of caches and of other sites'
logs, and uvicorn's access log is off for the same reason.
"""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse, PlainTextResponse

from services.teaching.station import TeachingStation

STATIC = Path(__file__).resolve().parent / "static"
ASSETS = {"station.js": "text/javascript; charset=utf-8", "station.css": "text/css; charset=utf-8"}
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'"
    ),
}


def token_matches(given: str | None, expected: str) -> bool:
    """Constant-time comparison, so the token cannot be guessed a character at a time."""
    return given is not None and secrets.compare_digest(given.encode(), expected.encode())


def create_app(station: TeachingStation) -> FastAPI:
    """The FastAPI app of ``station``; its lifespan starts and stops the station's bus side."""

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        station.start(asyncio.get_running_loop())
        try:
            yield
        finally:
            await station.stop()

    app = FastAPI(lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    @app.middleware("http")
    async def require_token(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        if not token_matches(request.query_params.get("token"), station.token):
            station.metrics.forbidden.labels("page").inc()
            response: Response = PlainTextResponse("403 forbidden\n", status_code=403)
        else:
            response = await call_next(request)
        response.headers.update(SECURITY_HEADERS)
        return response

    @app.get("/", response_class=HTMLResponse)
    async def page() -> HTMLResponse:
        # The token is URL-safe base64, so it can go into the page's asset links as it is.
        html = (STATIC / "index.html").read_text().replace("__TOKEN__", station.token)
        return HTMLResponse(html)

    @app.get("/static/{name}")
    async def asset(name: str) -> Response:
        if name not in ASSETS:
            return PlainTextResponse("404 not found\n", status_code=404)
        return Response((STATIC / name).read_bytes(), media_type=ASSETS[name])

    @app.websocket("/ws")
    async def socket(websocket: WebSocket) -> None:
        if not token_matches(websocket.query_params.get("token"), station.token):
            station.metrics.forbidden.labels("websocket").inc()
            await websocket.close(code=1008)  # before accept: the handshake gets HTTP 403
            return
        await websocket.accept()
        await station.attach(websocket)
        try:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    break
                data = message.get("text")
                if data is None:
                    data = message.get("bytes") or b""
                await station.on_client_text(websocket, data)
        except (WebSocketDisconnect, RuntimeError):  # RuntimeError: closed while receiving
            pass
        finally:
            station.detach(websocket)

    return app
