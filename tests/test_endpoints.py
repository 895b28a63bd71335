"""Endpoint parsing and the plain-TCP rule (security/endpoints.py)."""

from __future__ import annotations

import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.security import endpoints as eps


@pytest.mark.parametrize("text, insecure, want", [
    ("127.0.0.1:7447", False, "tls/127.0.0.1:7447"),
    ("127.0.0.1:7447", True, "tcp/127.0.0.1:7447"),
    ("tls/robot-pc:7447", True, "tls/robot-pc:7447"),     # --insecure only allows tcp/
    ("tls/[fd00::2]:7447", False, "tls/[fd00::2]:7447"),
    ("[::1]:0", False, "tls/[::1]:0"),
    ("quic/robot-site:7447", False, "quic/robot-site:7447"),
    ("tcp/0.0.0.0:7447", True, "tcp/0.0.0.0:7447"),
])
def test_resolve(text, insecure, want):
    assert eps.resolve([text], insecure) == (want,)


@pytest.mark.parametrize("text, listening, message", [
    ("tcp/127.0.0.1:7447", False, "plain TCP: use tls/"),
    ("tcp/192.168.1.20:7447", True, "refusing to listen on tcp/192.168.1.20:7447 without TLS"),
    ("tcp/127.0.0.1:7447", True, "plain TCP"),
    ("tls/127.0.0.1:70000", False, "port 70000 is outside 0-65535"),
    ("tls/127.0.0.1:-1", False, "outside 0-65535"),
    ("tls/127.0.0.1", False, "needs HOST:PORT"),
    ("udp/127.0.0.1:7447", False, "protocol 'udp' is not one of tls, quic, tcp"),
    ("tls/127.0.0.1:7447#iface=eth0", False, "has options"),
    ("tls/fd00::2:7447", False, "IPv6 in brackets"),
    ("tls/:7447", False, "no host"),
    ("tls/h:port", False, "is not a number"),
])
def test_refused_endpoints_say_why(text, listening, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        eps.resolve([text], insecure=False, listening=listening)


def test_loopback_and_tls_detection():
    assert eps.parse("localhost:1").loopback and eps.parse("[::1]:1").loopback
    assert not eps.parse("0.0.0.0:1").loopback and not eps.parse("robot:1").loopback
    assert eps.uses_tls(["tcp/a:1", "tls/b:2"]) and not eps.uses_tls(["tcp/a:1"])
    assert eps.uses_tls(["quic/a:1"]) and eps.schemes(["tls/a:1", "quic/b:2", "tls/c:3"]) == ("tls", "quic")
    with pytest.raises(ConfigError, match="no endpoint"):
        eps.resolve([])
