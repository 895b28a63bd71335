"""The headset server's HTTP side: the page build and the robot GLB from memory, gzip, headers.

Files are read and compressed once at start (the page is ~1 MB of JavaScript, the GLB ~1 MB),
so a request costs a dictionary lookup. The page itself needs the leader's token; its assets
(script, GLB) do not, they hold nothing that moves the robot.
"""

from __future__ import annotations

import gzip
import hmac
import mimetypes
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.inputs.xr.protocol import WS_PATH

GZIP_MIN_BYTES = 1024


@dataclass(frozen=True)
class Asset:
    body: bytes
    gzipped: bytes | None      # None when too small to be worth it
    content_type: str


def load_assets(web_dir: Path, glb: bytes) -> dict[str, Asset]:
    """Every file of the page build by URL path, plus `/robot.glb`."""
    files: dict[str, Asset] = {}
    for path in sorted(web_dir.rglob("*")):
        if path.is_file():
            rel = "/" + path.relative_to(web_dir).as_posix()
            ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            if path.suffix == ".js":
                ctype = "text/javascript"
            body = path.read_bytes()
            files[rel] = Asset(body, gzip.compress(body, 6) if len(body) > GZIP_MIN_BYTES else None,
                               ctype)
    files["/robot.glb"] = Asset(glb, gzip.compress(glb, 6), "model/gltf-binary")
    return files


def token_ok(path: str, token: str) -> bool:
    """Does the request path carry `?token=<token>` (compared in constant time)?"""
    query = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query)
    given = query.get("token", [""])[0]
    return bool(given) and hmac.compare_digest(given.encode(), token.encode())


def respond(connection, request, files: dict[str, Asset], token: str):
    """websockets' `process_request` hook: None lets the WebSocket handshake go on (its token
    is checked by the socket handler); anything else is answered here. Returns (response,
    refused: whether the token was wrong)."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    path = urllib.parse.urlsplit(request.path).path
    if path == WS_PATH:
        return None, False
    if path in ("/", "/index.html"):
        if not token_ok(request.path, token):
            return connection.respond(403, (
                "403 Forbidden: this page needs the leader's token. Open the URL the leader "
                "printed at start (https://<host>:<port>/?token=...).\n")), True
        path = "/index.html"
    asset = files.get(path)
    if asset is None:
        return connection.respond(404, f"404 Not Found: {path}\n"), False
    headers = Headers([("Content-Type", asset.content_type), ("Connection", "close"),
                       ("Cache-Control", "no-cache"),
                       ("Cross-Origin-Opener-Policy", "same-origin")])
    body = asset.body
    if asset.gzipped is not None and "gzip" in request.headers.get("Accept-Encoding", ""):
        body = asset.gzipped
        headers["Content-Encoding"] = "gzip"
    headers["Content-Length"] = str(len(body))
    return Response(200, "OK", headers, body), False
