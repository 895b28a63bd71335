"""The leader's self-signed certificate: SANs, cache reuse, regeneration, a user's own pair."""

from __future__ import annotations

import datetime as dt
import ssl

import pytest
from ar_puppeteer.inputs.xr import certs


def _now():
    return dt.datetime.now(dt.timezone.utc)


def test_sans_hold_hostname_localhost_and_ips(tmp_path):
    info = certs.ensure_cert(directory=tmp_path, ips=["192.168.7.20", "10.1.2.3"], hostname="rig")
    assert info.generated
    assert set(info.hostnames) == {"rig", "localhost"}
    assert set(info.ips) == {"127.0.0.1", "::1", "192.168.7.20", "10.1.2.3"}
    assert info.cert_path.parent == tmp_path
    assert (info.key_path.stat().st_mode & 0o777) == 0o600
    days = (info.not_after - _now()).days
    assert certs.VALID_DAYS - 2 <= days <= certs.VALID_DAYS
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(info.cert_path, info.key_path)  # Python's TLS accepts the pair


def test_default_ips_are_this_machines(tmp_path):
    info = certs.ensure_cert(directory=tmp_path)
    assert "127.0.0.1" in info.ips and "::1" in info.ips
    assert set(certs.lan_ips()) <= set(info.ips)
    assert "localhost" in info.hostnames


def test_ipv6_lan_addresses_are_in_the_sans(tmp_path):
    """Every global or unique-local IPv6 address of an interface (from the kernel's own list),
    never a link-local one (a URL cannot carry its zone id)."""
    table = tmp_path / "if_inet6"
    table.write_text("fd000000000000000000000000000002 04 40 00 82     eth0\n"
                     "fe8000000000000000fc00fffe000001 04 40 20 80     eth0\n"
                     "00000000000000000000000000000001 01 80 10 80       lo\n")
    assert certs._interface_ips6(str(table)) == {"fd00::2", "fe80::fc:ff:fe00:1", "::1"}
    real = {ip for ip in certs._interface_ips6() if not ip.startswith("fe80") and ip != "::1"}
    assert real <= set(certs.lan_ips())
    assert not any(ip.startswith("fe80") for ip in certs.lan_ips())
    info = certs.ensure_cert(directory=tmp_path / "c", ips=["192.168.7.20", "fd00::2"],
                             hostname="rig")
    assert {"fd00::2", "::1"} <= set(info.ips)


def test_cache_reused_when_nothing_changed(tmp_path):
    first = certs.ensure_cert(directory=tmp_path, ips=["192.168.7.20"], hostname="rig")
    pem = first.cert_path.read_bytes()
    second = certs.ensure_cert(directory=tmp_path, ips=["192.168.7.20"], hostname="rig")
    assert not second.generated
    assert second.cert_path.read_bytes() == pem


def test_regenerated_when_ips_change(tmp_path):
    first = certs.ensure_cert(directory=tmp_path, ips=["192.168.7.20"], hostname="rig")
    pem = first.cert_path.read_bytes()
    second = certs.ensure_cert(directory=tmp_path, ips=["192.168.9.5"], hostname="rig")
    assert second.generated
    assert second.cert_path.read_bytes() != pem
    assert "192.168.9.5" in second.ips and "192.168.7.20" not in second.ips


def test_regenerated_near_expiry(tmp_path):
    old = certs.ensure_cert(directory=tmp_path, ips=[], hostname="rig",
                            now=_now() - dt.timedelta(days=certs.VALID_DAYS - 10))
    assert (old.not_after - _now()).days < certs.RENEW_BEFORE_DAYS
    renewed = certs.ensure_cert(directory=tmp_path, ips=[], hostname="rig")
    assert renewed.generated
    assert (renewed.not_after - _now()).days > certs.RENEW_BEFORE_DAYS


def test_damaged_cache_is_regenerated(tmp_path):
    certs.ensure_cert(directory=tmp_path, ips=[], hostname="rig")
    (tmp_path / "cert.pem").write_text("not a certificate")
    again = certs.ensure_cert(directory=tmp_path, ips=[], hostname="rig")
    assert again.generated and "127.0.0.1" in again.ips


def test_user_cert_and_key_accepted_as_is(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    certs.generate(mine / "c.pem", mine / "k.pem", ["my.host"], ["10.9.9.9"])
    info = certs.ensure_cert(cert=mine / "c.pem", key=mine / "k.pem", directory=tmp_path / "cache")
    assert not info.generated
    assert info.cert_path == mine / "c.pem"
    assert info.hostnames == ("my.host",) and info.ips == ("10.9.9.9",)
    assert not (tmp_path / "cache").exists()


def test_user_pair_that_does_not_match_is_refused(tmp_path):
    certs.generate(tmp_path / "a.pem", tmp_path / "a.key", ["a"], [])
    certs.generate(tmp_path / "b.pem", tmp_path / "b.key", ["b"], [])
    with pytest.raises(certs.CertError, match="does not belong"):
        certs.ensure_cert(cert=tmp_path / "a.pem", key=tmp_path / "b.key")
    with pytest.raises(certs.CertError, match="both --cert and --key"):
        certs.ensure_cert(cert=tmp_path / "a.pem")
    with pytest.raises(certs.CertError, match="cannot read certificate"):
        certs.ensure_cert(cert=tmp_path / "missing.pem", key=tmp_path / "a.key")
