"""`ar-puppeteer pair`: the CA and role certificates, their reuse, export and checks."""

from __future__ import annotations

import datetime as dt
import ipaddress
import shutil

import pytest
from ar_puppeteer.apps import pair as pair_app
from ar_puppeteer.security import pki
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


def _cert(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_pair_makes_a_ca_and_one_certificate_per_role(tmp_path):
    rep = pki.pair(tmp_path, hosts=["robot-pc", "192.168.1.20", "fd00::20"])
    assert set(rep.made) == {"ca.crt", "ca.key", *(f"{r}.{e}" for r in pki.ROLES for e in ("crt", "key"))}
    assert (tmp_path.stat().st_mode & 0o777) == 0o700
    ca = _cert(tmp_path / "ca.crt")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in pki.ROLES:
        assert (tmp_path / f"{role}.key").stat().st_mode & 0o777 == 0o600
        c = _cert(tmp_path / f"{role}.crt")
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert isinstance(c.public_key(), ec.EllipticCurvePublicKey) and c.public_key().curve.name == "secp256r1"
        c.verify_directly_issued_by(ca)
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku
        # only the two routers may serve: a leader's certificate cannot pose as a follower
        assert (ExtendedKeyUsageOID.SERVER_AUTH in eku) == (role in ("follower", "relay"))
        assert pki.find_credentials(role, tmp_path).check() == role
    names, ips = pki.sans(_cert(tmp_path / "follower.crt"))
    assert {"robot-pc", "localhost"} <= set(names)
    assert {"192.168.1.20", "fd00::20", "127.0.0.1", "::1"} <= set(ips)
    local_names, local_ips = pki.local_addresses()
    assert set(local_ips) <= set(ips) and any(ipaddress.ip_address(i).version == 6 for i in ips)


def test_the_relay_names_the_operator_site_not_the_robot(tmp_path):
    rep = pki.pair(tmp_path, include_local=False, hosts=["robot-pc"], relay_hosts=["ops-pc", "10.1.0.2"])
    assert pki.sans(_cert(tmp_path / "relay.crt")) == (("ops-pc",), ("10.1.0.2",))
    assert pki.sans(_cert(tmp_path / "follower.crt")) == (("robot-pc",), ())
    assert (rep.relay_names, rep.relay_ips) == (("ops-pc",), ("10.1.0.2",))
    moved = pki.pair(tmp_path, include_local=False, hosts=["robot-pc"], relay_hosts=["ops-pc"])
    assert moved.made == ["relay.crt", "relay.key"]          # only the relay's names changed


def test_later_runs_reuse_and_reissue_only_what_changed(tmp_path):
    pki.pair(tmp_path, include_local=False, hosts=["10.0.0.5"])
    leader_pem = (tmp_path / "leader.crt").read_bytes()
    again = pki.pair(tmp_path, include_local=False, hosts=["10.0.0.5"])
    assert again.made == [] and "leader.crt" in again.reused
    moved = pki.pair(tmp_path, include_local=False, hosts=["10.0.0.6"])   # the robot PC moved
    assert moved.made == ["follower.crt", "follower.key"]
    assert (tmp_path / "leader.crt").read_bytes() == leader_pem
    assert pki.sans(_cert(tmp_path / "follower.crt"))[1] == ("10.0.0.6",)
    (tmp_path / "viewer.key").write_text("garbage")   # unusable files are made again
    assert set(pki.pair(tmp_path, include_local=False, hosts=["10.0.0.6"]).made) == {"viewer.crt", "viewer.key"}
    fresh = pki.pair(tmp_path, include_local=False, force=True)
    assert "ca.key" in fresh.made and (tmp_path / "leader.crt").read_bytes() != leader_pem


def test_export_copies_one_role_without_the_ca_key(tmp_path):
    pki.pair(tmp_path / "pki", include_local=False)
    written = pki.export("follower", tmp_path / "robot", tmp_path / "pki")
    assert sorted(p.name for p in written) == ["ca.crt", "follower.crt", "follower.key"]
    assert not (tmp_path / "robot" / "ca.key").exists()
    assert (tmp_path / "robot" / "follower.key").stat().st_mode & 0o777 == 0o600
    assert pki.find_credentials("follower", tmp_path / "robot").check() == "follower"
    with pytest.raises(pki.CredentialsError, match="no 'leader' credentials"):
        pki.find_credentials("leader", tmp_path / "robot")
    # pairing on the robot PC would silently start a second CA: refused unless --force
    with pytest.raises(pki.CredentialsError, match="without its key"):
        pki.pair(tmp_path / "robot", include_local=False)


def test_mismatched_or_foreign_files_are_refused_with_the_reason(tmp_path):
    pki.pair(tmp_path / "a", include_local=False)
    pki.pair(tmp_path / "b", include_local=False)
    a, b = tmp_path / "a", tmp_path / "b"
    with pytest.raises(pki.CredentialsError, match="does not belong"):
        pki.Credentials(a / "ca.crt", a / "leader.crt", a / "viewer.key").check()
    with pytest.raises(pki.CredentialsError, match="not issued by the CA"):
        pki.Credentials(a / "ca.crt", b / "leader.crt", b / "leader.key").check()
    with pytest.raises(pki.CredentialsError, match="cannot read"):
        pki.Credentials(a / "ca.crt", a / "nope.crt", a / "leader.key").check()
    shutil.copy(a / "viewer.crt", a / "leader.crt")
    shutil.copy(a / "viewer.key", a / "leader.key")
    with pytest.raises(pki.CredentialsError, match="common name 'viewer'"):
        pki.find_credentials("leader", a)
    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=pki.ROLE_DAYS + 1)
    with pytest.raises(pki.CredentialsError, match="valid only"):
        pki.Credentials(b / "ca.crt", b / "leader.crt", b / "leader.key").check(later)


def test_pair_command_prints_what_it_did_and_exports(tmp_path, capsys):
    assert pair_app.main(["--dir", str(tmp_path / "pki"), "--host", "robot-pc"]) == 0
    out = capsys.readouterr().out
    assert "made:" in out and "robot-pc" in out
    assert pair_app.main(["--dir", str(tmp_path / "pki"), "--export", "follower",
                          "--to", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ca.crt", "follower.crt", "follower.key"]
    assert pair_app.main(["--dir", str(tmp_path / "pki"), "--export", "pilot", "--to", str(tmp_path)]) == 2
    assert "unknown role 'pilot'" in capsys.readouterr().err
