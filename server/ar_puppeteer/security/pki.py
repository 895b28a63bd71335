"""`ar-puppeteer pair`'s certificates: a small local CA and one certificate per role.

Every zenoh session presents one of these over `tls/` (mutual TLS); the follower's router lets a
session do what its certificate's common name (the role) allows (`security/acl.py`). Layout of a
PKI directory (default `$XDG_CONFIG_HOME/ar-puppeteer/pki`, mode 0700, keys 0600):

    ca.crt  ca.key                  the authority (the key stays on the machine that pairs)
    <role>.crt  <role>.key          follower, leader, recorder, viewer, camera, relay

Keys are ECDSA P-256. Role certificates carry CN = role, extended key usage clientAuth (the
follower's and the relay's also serverAuth) and, for those two servers, every host name and IP
(v4 and v6) they may be dialled at, because a connecting session checks the address it dialled
against them. The relay is the operator site's router (`ar-puppeteer router`, docs/remote.md):
it serves the operator's sessions and carries them to the robot site's router. Files are
reused on later runs; a missing or unusable one is made again, and the follower's certificate is
re-issued when its names change. A lab with its own CA can put its own files in a directory with
these names (`--pki DIR`), or name them one by one (`--tls-ca/--tls-cert/--tls-key`).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path

from ar_puppeteer.core.errors import ArPuppeteerError

ROLES = ("follower", "leader", "recorder", "viewer", "camera", "relay")
SERVERS = ("follower", "relay")
"""Roles whose certificate may serve a TLS listener (extended key usage serverAuth)."""
CA_DAYS = 3650
ROLE_DAYS = 825
RENEW_BEFORE_DAYS = 30


class CredentialsError(ArPuppeteerError):
    """Certificates missing, unreadable, mismatched or not issued by the configured CA."""


@dataclass(frozen=True)
class Credentials:
    """What one zenoh session presents and trusts: the CA certificate, its own certificate + key."""

    ca: Path
    cert: Path
    key: Path

    def check(self, now: dt.datetime | None = None) -> str:
        """Raise CredentialsError unless the three files belong together; return the cert's CN."""
        ca = _load_cert(self.ca, "CA certificate")
        cert = _load_cert(self.cert, "certificate")
        key = _load_key(self.key)
        if _spki(cert.public_key()) != _spki(key.public_key()):
            raise CredentialsError(f"the key {self.key} does not belong to the certificate {self.cert}")
        _check_issued_by(cert, ca, self.cert, self.ca)
        now = now or _now()
        for c, path in ((ca, self.ca), (cert, self.cert)):
            if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
                raise CredentialsError(f"{path} is valid only from {c.not_valid_before_utc:%Y-%m-%d} "
                                       f"to {c.not_valid_after_utc:%Y-%m-%d}: run `ar-puppeteer pair` again")
        return common_name(cert)


@dataclass
class PairReport:
    directory: Path
    made: list[str] = field(default_factory=list)      # files written by this run
    reused: list[str] = field(default_factory=list)
    follower_names: tuple[str, ...] = ()
    follower_ips: tuple[str, ...] = ()
    relay_names: tuple[str, ...] = ()
    relay_ips: tuple[str, ...] = ()


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def default_dir() -> Path:
    """`$XDG_CONFIG_HOME/ar-puppeteer/pki` (default `~/.config/ar-puppeteer/pki`)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "ar-puppeteer" / "pki"


def role_credentials(role: str, directory: Path | None = None) -> Credentials:
    """The file names of `role` in a PKI directory (they may not exist yet)."""
    if role not in ROLES:
        raise CredentialsError(f"unknown role '{role}'; valid: {', '.join(ROLES)}")
    d = Path(directory) if directory is not None else default_dir()
    return Credentials(d / "ca.crt", d / f"{role}.crt", d / f"{role}.key")


def find_credentials(role: str, directory: Path | None = None) -> Credentials:
    """`role`'s files, checked; CredentialsError with what to run when they are missing or bad."""
    creds = role_credentials(role, directory)
    missing = [p for p in (creds.ca, creds.cert, creds.key) if not p.is_file()]
    if missing:
        raise CredentialsError(
            f"no '{role}' credentials in {creds.ca.parent} (missing {', '.join(p.name for p in missing)}): "
            "run `ar-puppeteer pair` on the pairing machine (copy the files to this one), "
            "or use --insecure for plain TCP")
    cn = creds.check()
    if cn != role:
        raise CredentialsError(f"{creds.cert} has common name '{cn}', expected '{role}'")
    return creds


# --- addresses the follower may be dialled at -----------------------------------------------------
def local_addresses() -> tuple[list[str], list[str]]:
    """(host names, IPs) of this machine: hostname(s), localhost, loopback, every interface
    address IPv4 and IPv6 (link-local ones excluded: they need a scope id nobody dials)."""
    host = socket.gethostname() or "localhost"
    names = {host, "localhost"}
    try:
        names.add(socket.getfqdn(host))
    except OSError:
        pass
    ips = {"127.0.0.1", "::1"}
    try:
        for info in socket.getaddrinfo(host, None):
            ips.add(info[4][0].split("%")[0])
    except OSError:
        pass
    ips |= _interface_ips()
    keep = []
    for ip in ips:
        try:
            addr = ipaddress.ip_address(ip)
        except ValueError:
            continue
        if not (addr.is_link_local or addr.is_unspecified or addr.is_multicast):
            keep.append(str(addr))
    return sorted(n for n in names if n), sorted(keep, key=_ip_order)


def _ip_order(ip: str) -> tuple[int, int]:
    addr = ipaddress.ip_address(ip)
    return addr.version, int(addr)


def _interface_ips() -> set[str]:
    """Interface addresses without sending packets: IPv6 from /proc/net/if_inet6, IPv4 via
    SIOCGIFADDR (Linux; elsewhere only what the host name resolves to)."""
    ips: set[str] = set()
    try:
        for line in Path("/proc/net/if_inet6").read_text().splitlines():
            raw = line.split()[0]
            ips.add(str(ipaddress.IPv6Address(bytes.fromhex(raw))))
    except (OSError, ValueError, IndexError):
        pass
    try:
        import fcntl
        import struct

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _, name in socket.if_nameindex():
                try:
                    res = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))
                    ips.add(socket.inet_ntoa(res[20:24]))
                except OSError:
                    continue
    except (ImportError, OSError):
        pass
    return ips


def split_hosts(hosts) -> tuple[list[str], list[str]]:
    """User-given names/IPs -> (DNS names, IPs)."""
    names, ips = [], []
    for h in hosts:
        h = h.strip().strip("[]")
        if not h:
            continue
        try:
            ips.append(str(ipaddress.ip_address(h)))
        except ValueError:
            names.append(h)
    return names, ips


# --- making and reusing files ---------------------------------------------------------------------
def pair(directory: Path | None = None, hosts=(), force: bool = False,
         now: dt.datetime | None = None, include_local: bool = True,
         relay_hosts=()) -> PairReport:
    """Make (or reuse) the CA and every role's certificate in `directory`.

    `hosts`: extra names/IPs for the follower's certificate (the robot PC's, when pairing on
    another machine); `relay_hosts` the same for the relay's (the operator site's router);
    `include_local` adds this machine's own names and addresses to both."""
    from cryptography.hazmat.primitives.asymmetric import ec

    d = Path(directory) if directory is not None else default_dir()
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    now = now or _now()
    report = PairReport(d)
    local = local_addresses() if include_local else ([], [])

    def server_names(extra) -> tuple[tuple[str, ...], tuple[str, ...]]:
        extra_names, extra_ips = split_hosts(extra)
        return (tuple(sorted(set(local[0]) | set(extra_names))),
                tuple(sorted(set(local[1]) | set(extra_ips), key=_ip_order)))

    served = {"follower": server_names(hosts), "relay": server_names(relay_hosts)}
    report.follower_names, report.follower_ips = served["follower"]
    report.relay_names, report.relay_ips = served["relay"]

    ca_crt, ca_key = d / "ca.crt", d / "ca.key"
    ca = ca_pkey = None
    if not force and ca_crt.is_file() and ca_key.is_file():
        try:
            ca, ca_pkey = _load_cert(ca_crt, "CA certificate"), _load_key(ca_key)
            if _spki(ca.public_key()) != _spki(ca_pkey.public_key()) or \
                    ca.not_valid_after_utc - now < dt.timedelta(days=RENEW_BEFORE_DAYS):
                ca = ca_pkey = None
        except CredentialsError:
            ca = ca_pkey = None
    if ca is None:
        if not force and ca_crt.is_file() and not ca_key.is_file():
            raise CredentialsError(
                f"{ca_crt} exists without its key: this machine was given certificates by another "
                "one (or a lab CA); pair on that machine, or pass --force to start a new CA here "
                "(every other machine then needs the new files)")
        ca_pkey = ec.generate_private_key(ec.SECP256R1())
        ca = _issue_ca(ca_pkey, now)
        _write_key(ca_key, ca_pkey)
        _write_cert(ca_crt, ca)
        report.made += [ca_crt.name, ca_key.name]
        force = True   # certificates of an old CA are worthless now
    else:
        report.reused.append(ca_crt.name)
    for role in ROLES:
        creds = role_credentials(role, d)
        want = served.get(role, ((), ()))
        if not force and _reusable(creds, want, now):
            report.reused.append(creds.cert.name)
            continue
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _issue_role(role, key, ca, ca_pkey, want[0], want[1], now)
        _write_key(creds.key, key)
        _write_cert(creds.cert, cert)
        report.made += [creds.cert.name, creds.key.name]
    return report


def _reusable(creds: Credentials, want: tuple[tuple[str, ...], tuple[str, ...]], now) -> bool:
    try:
        cn = creds.check(now)
    except CredentialsError:
        return False
    cert = _load_cert(creds.cert, "certificate")
    if cn != creds.cert.stem or cert.not_valid_after_utc - now < dt.timedelta(days=RENEW_BEFORE_DAYS):
        return False
    dns, ips = sans(cert)
    return set(dns) == set(want[0]) and set(ips) == set(want[1])


def export(role: str, dest: Path, directory: Path | None = None) -> list[Path]:
    """Copy what a machine running `role` needs (ca.crt, <role>.crt, <role>.key; never the CA
    key) into `dest` (mode 0700, key 0600). Returns the written paths."""
    creds = find_credentials(role, directory)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    os.chmod(dest, 0o700)
    out = []
    for src in (creds.ca, creds.cert, creds.key):
        target = dest / src.name
        shutil.copyfile(src, target)
        os.chmod(target, 0o600 if src.suffix == ".key" else 0o644)
        out.append(target)
    return out


def use_temporary_pki(prefix: str = "ar-puppeteer-") -> Path:
    """Point `$XDG_CONFIG_HOME` (this process and the processes it starts) at a new temporary
    directory holding a fresh PKI; returns the PKI directory. For tests and benchmarks, which
    must neither need nor touch the user's own certificates."""
    import tempfile

    home = Path(tempfile.mkdtemp(prefix=prefix))
    os.environ["XDG_CONFIG_HOME"] = str(home)
    here = ["127.0.0.1", "::1", "localhost"]
    return pair(include_local=False, hosts=here, relay_hosts=here).directory


# --- x509 helpers -------------------------------------------------------------------------------
def _load_cert(path: Path, what: str):
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError) as exc:
        raise CredentialsError(f"cannot read {what} {path}: {exc}") from None


def _load_key(path: Path):
    from cryptography.hazmat.primitives import serialization

    try:
        return serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise CredentialsError(f"cannot read private key {path} (PEM, unencrypted): {exc}") from None


def _spki(public_key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public_key.public_bytes(serialization.Encoding.DER,
                                   serialization.PublicFormat.SubjectPublicKeyInfo)


def _check_issued_by(cert, ca, cert_path: Path, ca_path: Path) -> None:
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, Exception) as exc:   # InvalidSignature is not a ValueError
        raise CredentialsError(f"{cert_path} was not issued by the CA {ca_path} ({exc or 'bad signature'}): "
                               "pair again, or copy the matching ca.crt") from None


def common_name(cert) -> str:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def sans(cert) -> tuple[tuple[str, ...], tuple[str, ...]]:
    from cryptography import x509

    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return (), ()
    return (tuple(ext.get_values_for_type(x509.DNSName)),
            tuple(str(ip) for ip in ext.get_values_for_type(x509.IPAddress)))


def _builder(subject: str, issuer, public_key, now: dt.datetime, days: int):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ar-puppeteer"),
                      x509.NameAttribute(NameOID.COMMON_NAME, subject)])
    return (x509.CertificateBuilder()
            .subject_name(name).issuer_name(issuer if issuer is not None else name)
            .public_key(public_key).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False))


def _issue_ca(key, now: dt.datetime):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    host = socket.gethostname() or "localhost"
    b = _builder(f"ar-puppeteer CA ({host}, {now:%Y-%m-%d})", None, key.public_key(), now, CA_DAYS)
    b = b.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
    b = b.add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                      key_encipherment=False, data_encipherment=False,
                                      key_agreement=False, key_cert_sign=True, crl_sign=True,
                                      encipher_only=False, decipher_only=False), critical=True)
    return b.sign(key, hashes.SHA256())


def _issue_role(role: str, key, ca, ca_key, names, ips, now: dt.datetime):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    b = _builder(role, ca.subject, key.public_key(), now, ROLE_DAYS)
    b = b.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
    b = b.add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                      key_encipherment=False, data_encipherment=False,
                                      key_agreement=False, key_cert_sign=False, crl_sign=False,
                                      encipher_only=False, decipher_only=False), critical=True)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if role in SERVERS:   # only the routers may serve: a leader certificate cannot pose as one
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    b = b.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    b = b.add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                        critical=False)
    if names or ips:
        b = b.add_extension(x509.SubjectAlternativeName(
            [x509.DNSName(n) for n in names] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]),
            critical=False)
    return b.sign(ca_key, hashes.SHA256())


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
