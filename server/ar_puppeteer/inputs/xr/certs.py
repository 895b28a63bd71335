"""The leader's TLS certificate: self-signed, cached, and valid for every address a headset may use.

WebXR off localhost needs a secure context, and the Quest browser checks the address it dialled
against the certificate's subjectAltName. So the SANs carry the hostname, `localhost`,
`127.0.0.1`, `::1` and every LAN IP of this machine, IPv4 and IPv6 (global and unique-local;
link-local `fe80::` addresses need a zone id no browser URL carries); the certificate is regenerated when that set of IPs
changes (a new Wi-Fi) or when it nears expiry, so the one-time "proceed" on the headset is needed
only again after such a change. A user's own `--cert/--key` pair is checked and used as is.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import socket
import struct
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.core.errors import ArPuppeteerError

VALID_DAYS = 365
RENEW_BEFORE_DAYS = 30


class CertError(ArPuppeteerError):
    """A certificate or key could not be read, or they do not belong together."""


@dataclass(frozen=True)
class CertInfo:
    cert_path: Path
    key_path: Path
    generated: bool                  # True when this call wrote a new pair
    hostnames: tuple[str, ...]       # DNS SANs
    ips: tuple[str, ...]             # IP SANs
    not_after: dt.datetime


def config_dir() -> Path:
    """`$XDG_CONFIG_HOME/ar-puppeteer` (default `~/.config/ar-puppeteer`)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "ar-puppeteer"


def _interface_ips() -> set[str]:
    """IPv4 addresses of the local interfaces, read with SIOCGIFADDR (Linux; no packets sent)."""
    ips: set[str] = set()
    try:
        import fcntl
    except ImportError:
        return ips
    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return ips
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for name in names:
            try:
                req = struct.pack("256s", name.encode()[:15])
                res = fcntl.ioctl(s.fileno(), 0x8915, req)  # SIOCGIFADDR
                ips.add(socket.inet_ntoa(res[20:24]))
            except OSError:
                continue
    return ips


def _interface_ips6(path: str = "/proc/net/if_inet6") -> set[str]:
    """IPv6 addresses of the local interfaces (Linux: one hex address per line)."""
    ips: set[str] = set()
    try:
        with open(path) as f:
            for line in f:
                hexaddr = line.split()[0] if line.strip() else ""
                if len(hexaddr) == 32:
                    ips.add(str(ipaddress.IPv6Address(bytes.fromhex(hexaddr))))
    except (OSError, ValueError):
        pass
    return ips


def lan_ips() -> list[str]:
    """This machine's non-loopback IPv4 and IPv6 addresses (IPv4 first, each sorted): what a
    headset on the LAN can dial."""
    found = _interface_ips() | _interface_ips6()
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None):
            if info[0] in (socket.AF_INET, socket.AF_INET6):
                found.add(info[4][0].split("%")[0])
    except OSError:
        pass
    out = []
    for ip in found:
        try:
            addr = ipaddress.ip_address(ip)
        except ValueError:
            continue
        if not (addr.is_loopback or addr.is_unspecified or addr.is_link_local):
            out.append(str(addr))
    return sorted(set(out), key=lambda s: (ipaddress.ip_address(s).version, ipaddress.ip_address(s)))


def _load(cert_path: Path, key_path: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except (OSError, ValueError) as exc:
        raise CertError(f"cannot read certificate {cert_path}: {exc}") from None
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise CertError(f"cannot read private key {key_path} (PEM, unencrypted): {exc}") from None
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    if cert.public_key().public_bytes(enc, pub) != key.public_key().public_bytes(enc, pub):
        raise CertError(f"the key {key_path} does not belong to the certificate {cert_path}")
    return cert, key


def _sans(cert) -> tuple[tuple[str, ...], tuple[str, ...]]:
    from cryptography import x509

    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return (), ()
    dns = tuple(ext.get_values_for_type(x509.DNSName))
    ips = tuple(str(ip) for ip in ext.get_values_for_type(x509.IPAddress))
    return dns, ips


def _info(cert, cert_path: Path, key_path: Path, generated: bool) -> CertInfo:
    dns, ips = _sans(cert)
    return CertInfo(cert_path, key_path, generated, dns, ips, cert.not_valid_after_utc)


def generate(cert_path: Path, key_path: Path, hostnames: list[str], ips: list[str],
             now: dt.datetime | None = None, valid_days: int = VALID_DAYS) -> None:
    """Write a fresh self-signed EC P-256 pair (key file mode 0600)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = now or dt.datetime.now(dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"ar-puppeteer {hostnames[0]}")])
    san = x509.SubjectAlternativeName(
        [x509.DNSName(h) for h in hostnames] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips])
    cert = (x509.CertificateBuilder()
            .subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=valid_days))
            .add_extension(san, critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(key, hashes.SHA256()))
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key_bytes = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption())
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def ensure_cert(cert: str | Path | None = None, key: str | Path | None = None,
                directory: str | Path | None = None, ips: list[str] | None = None,
                hostname: str | None = None, now: dt.datetime | None = None) -> CertInfo:
    """The certificate to serve with: the user's pair, else the cached one, else a new one.

    The cached pair is reused while its IP SANs equal the loopbacks + the current LAN IPs, its DNS
    SANs hold the hostname, and it is valid for more than RENEW_BEFORE_DAYS.
    """
    if (cert is None) != (key is None):
        raise CertError("give both --cert and --key, or neither (a self-signed pair is generated)")
    if cert is not None:
        c, _ = _load(Path(cert), Path(key))
        return _info(c, Path(cert), Path(key), generated=False)
    now = now or dt.datetime.now(dt.timezone.utc)
    host = hostname or socket.gethostname() or "localhost"
    want_dns = [host] + (["localhost"] if host != "localhost" else [])
    loop = ["127.0.0.1", "::1"]
    want_ips = loop + [i for i in (lan_ips() if ips is None else ips) if i not in loop]
    root = Path(directory) if directory is not None else config_dir()
    cert_path, key_path = root / "cert.pem", root / "key.pem"
    if cert_path.is_file() and key_path.is_file():
        try:
            c, _ = _load(cert_path, key_path)
            dns, have_ips = _sans(c)
            fresh = c.not_valid_after_utc - now > dt.timedelta(days=RENEW_BEFORE_DAYS)
            if fresh and set(have_ips) == set(want_ips) and set(want_dns) <= set(dns):
                return _info(c, cert_path, key_path, generated=False)
        except CertError:
            pass  # unreadable cache: regenerate
    generate(cert_path, key_path, want_dns, want_ips, now=now)
    c, _ = _load(cert_path, key_path)
    return _info(c, cert_path, key_path, generated=True)
