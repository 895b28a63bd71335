"""zenoh endpoints as the CLIs take them, and the rule for plain TCP.

An endpoint is `tls/HOST:PORT`, `quic/HOST:PORT` (mutual TLS over UDP, the same certificates),
`tcp/HOST:PORT` or just `HOST:PORT` (IPv6 in brackets: `tls/[fd00::2]:7447`). A bare
`HOST:PORT` means TLS, or plain TCP under `--insecure`. Plain TCP
is refused without `--insecure`: whoever can reach such a port can read everything and move
the arm. Pure parsing (no zenoh): options are checked before anything starts.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from ar_puppeteer.core.errors import ConfigError

SCHEMES = ("tls", "quic", "tcp")
SECURE = ("tls", "quic")   # mutual TLS: the certificate names the role
ANY_INTERFACE = ("0.0.0.0", "::")


@dataclass(frozen=True)
class Endpoint:
    scheme: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}/{host}:{self.port}"

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False


def parse(text: str, default_scheme: str = "tls") -> Endpoint:
    """`[scheme/]host:port` -> Endpoint; ConfigError saying what is wrong otherwise."""
    raw = text.strip()
    scheme, sep, rest = raw.partition("/")
    if not sep:
        scheme, rest = default_scheme, raw
    if scheme not in SCHEMES:
        raise ConfigError(f"endpoint '{text}': protocol '{scheme}' is not one of {', '.join(SCHEMES)} "
                          "(write tls/HOST:PORT)")
    if any(c in rest for c in "?#/"):
        raise ConfigError(f"endpoint '{text}' has options or a path; write {scheme}/HOST:PORT")
    if rest.startswith("["):
        host, close, port_text = rest[1:].partition("]")
        if not close or not port_text.startswith(":"):
            raise ConfigError(f"endpoint '{text}': write IPv6 hosts as [ADDRESS]:PORT")
        port_text = port_text[1:]
    else:
        host, colon, port_text = rest.rpartition(":")
        if not colon or ":" in host:
            raise ConfigError(f"endpoint '{text}' needs HOST:PORT (IPv6 in brackets: [::1]:7447)")
    if not host:
        raise ConfigError(f"endpoint '{text}' has no host")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"endpoint '{text}': port '{port_text}' is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"endpoint '{text}': port {port} is outside 0-65535")
    return Endpoint(scheme, host, port)


def resolve(endpoints, insecure: bool = False, listening: bool = False,
            what: str = "endpoint") -> tuple[str, ...]:
    """Endpoints in the zenoh form, or ConfigError when one is plain TCP without `insecure`."""
    out = []
    for text in endpoints:
        ep = parse(text, "tcp" if insecure else "tls")
        if ep.scheme == "tcp" and not insecure:
            if listening and not ep.loopback:
                raise ConfigError(
                    f"refusing to listen on {ep} without TLS: anyone on the network could move the "
                    "arm. Run `ar-puppeteer pair` and listen on tls/ (see README, real robot), or "
                    "pass --insecure if this network is yours alone")
            raise ConfigError(f"{what} {ep} is plain TCP: use tls/ (credentials from "
                              "`ar-puppeteer pair`) or pass --insecure")
        out.append(str(ep))
    if not out:
        raise ConfigError(f"no {what} given")
    return tuple(out)


def uses_tls(endpoints) -> bool:
    """Any endpoint over TLS (tls/ or quic/): the session then presents its certificate."""
    return any(str(e).split("/", 1)[0] in SECURE for e in endpoints)


def schemes(endpoints) -> tuple[str, ...]:
    """The protocols of `endpoints`, in first-seen order."""
    out: list[str] = []
    for e in endpoints:
        scheme = str(e).split("/", 1)[0]
        if scheme not in out:
            out.append(scheme)
    return tuple(out)
