"""The headset server's HTTP side: the page build and the robot GLB from memory, gzip, headers.

Files are read and compressed once at start (the page is ~1 MB of JavaScript, the GLB ~1 MB),
so a request costs a dictionary lookup. The page itself needs the leader's token; its assets
(script, GLB) do not, they hold nothing that moves the robot. The page is served `no-cache`;
the script and the GLB are named by their content's digest (`/app.<digest>.js`, the page's
reference rewritten to it) and served `immutable` for a year, so a reload fetches ~2 kB, not
the whole build, and a new build can never be mixed with a cached old one.

Every answer (page, asset, 403, 404) carries the same security headers (`security_headers`):
a Content-Security-Policy that allows only this origin's script, the page's own inline style
(by hash), images from data:/blob: (the GLB's textures) and connections to this server, and no
framing (`frame-ancestors 'none'`, X-Frame-Options); `X-Content-Type-Options: nosniff`; no
Referer (the page URL carries the token). The WebSocket handshake must come from a page of this
server: a browser always sends `Origin`, and one naming another site is refused (403), so a
foreign page cannot drive the arm through a user's browser even with a leaked token.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import hmac
import re
import mimetypes
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.inputs.xr.protocol import WS_PATH

GZIP_MIN_BYTES = 1024


NO_CACHE = "no-cache"                                   # the browser asks again each time
IMMUTABLE = "public, max-age=31536000, immutable"       # a digest-named file never changes
DIGEST_CHARS = 16                                       # hex characters of SHA-256 in a name


@dataclass(frozen=True)
class Asset:
    body: bytes
    gzipped: bytes | None      # None when too small to be worth it
    content_type: str
    cache: str = NO_CACHE      # Cache-Control


def digest_path(path: str, body: bytes) -> str:
    """`/app.js` -> `/app.<sha256 prefix>.js`: a name that changes with the content, so a
    browser may keep it forever and a new build is fetched under its new name."""
    stem, dot, suffix = path.rpartition(".")
    digest = hashlib.sha256(body).hexdigest()[:DIGEST_CHARS]
    return f"{stem}.{digest}.{suffix}" if dot and "/" not in suffix else f"{path}.{digest}"


_STYLE = re.compile(rb"<style>(.*?)</style>", re.S)


def style_hashes(html: bytes) -> list[str]:
    """CSP source expressions for the page's inline <style> blocks."""
    return ["'sha256-" + base64.b64encode(hashlib.sha256(m).digest()).decode() + "'"
            for m in _STYLE.findall(html)]


def security_headers(host: str, styles: list[str]) -> list[tuple[str, str]]:
    """The headers every answer carries; `host` is the request's Host (for connect-src)."""
    connect = "'self'" + (f" wss://{host}" if host else "")
    csp = ("default-src 'none'; script-src 'self'; style-src 'self' " + " ".join(styles) + "; "
           "img-src 'self' data: blob:; connect-src " + connect + "; "
           "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
    return [("Content-Security-Policy", csp), ("X-Content-Type-Options", "nosniff"),
            ("X-Frame-Options", "DENY"), ("Referrer-Policy", "no-referrer"),
            ("Cross-Origin-Opener-Policy", "same-origin"),
            ("Cross-Origin-Resource-Policy", "same-origin")]


def origin_ok(request) -> bool:
    """A WebSocket handshake without Origin (not a browser) or from this server's own page."""
    origin = request.headers.get("Origin")
    if origin is None:
        return True
    host = request.headers.get("Host", "")
    return bool(host) and hmac.compare_digest(origin.lower(), f"https://{host}".lower())


_REF = re.compile(rb'(src|href)="([A-Za-z0-9_.-]+)"')


def load_assets(web_dir: Path, glb: bytes) -> dict[str, Asset]:
    """Every file of the page build by URL path, each also under its digest name
    (`digest_path`, cached for good), plus `/robot.glb`. The page (no-cache) names its script
    by digest, so a reload costs one small request unless the build changed."""
    files: dict[str, Asset] = {}
    hashed: dict[str, str] = {}
    for path in sorted(web_dir.rglob("*")):
        if path.is_file():
            rel = "/" + path.relative_to(web_dir).as_posix()
            ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            if path.suffix == ".js":
                ctype = "text/javascript"
            body = path.read_bytes()
            files[rel] = Asset(body, gzip.compress(body, 6) if len(body) > GZIP_MIN_BYTES else None,
                               ctype)
            if rel != "/index.html":
                hashed[rel] = digest_path(rel, body)
    for rel, name in hashed.items():
        plain = files[rel]
        files[name] = Asset(plain.body, plain.gzipped, plain.content_type, IMMUTABLE)
    page = files.get("/index.html")
    if page is not None:
        def by_digest(m: re.Match) -> bytes:
            name = hashed.get("/" + m.group(2).decode())
            return m.group(0) if name is None else m.group(1) + b'="' + name[1:].encode() + b'"'

        body = _REF.sub(by_digest, page.body)
        files["/index.html"] = Asset(body, gzip.compress(body, 6) if len(body) > GZIP_MIN_BYTES
                                     else None, page.content_type)
    files["/robot.glb"] = Asset(glb, gzip.compress(glb, 6), "model/gltf-binary")
    files[digest_path("/robot.glb", glb)] = Asset(glb, files["/robot.glb"].gzipped,
                                                  "model/gltf-binary", IMMUTABLE)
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
    page = files.get("/index.html")
    secure = security_headers(request.headers.get("Host", ""),
                              style_hashes(page.body) if page is not None else [])

    def refuse(code: int, text: str):
        response = connection.respond(code, text)
        for name, value in secure:
            response.headers[name] = value
        return response

    if path == WS_PATH:
        if not origin_ok(request):
            return refuse(403, "403 Forbidden: WebSocket from a foreign Origin "
                               f"({request.headers.get('Origin')})\n"), True
        return None, False
    if path in ("/", "/index.html"):
        if not token_ok(request.path, token):
            return refuse(403, (
                "403 Forbidden: this page needs the leader's token. Open the URL the leader "
                "printed at start (https://<host>:<port>/?token=...).\n")), True
        path = "/index.html"
    asset = files.get(path)
    if asset is None:
        return refuse(404, f"404 Not Found: {path}\n"), False
    headers = Headers([("Content-Type", asset.content_type), ("Connection", "close"),
                       ("Cache-Control", asset.cache), *secure])
    body = asset.body
    if asset.gzipped is not None and "gzip" in request.headers.get("Accept-Encoding", ""):
        body = asset.gzipped
        headers["Content-Encoding"] = "gzip"
    headers["Content-Length"] = str(len(body))
    return Response(200, "OK", headers, body), False
