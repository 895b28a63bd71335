"""Options every process shares, written once; each process's options class inherits them.

    @dataclass(frozen=True, kw_only=True)
    class RecordOptions(LogOptions, SecurityOptions, ConnectOptions, RobotOptions): ...

(tyro lists the flags of the last base first.)

`check_*` methods validate before anything starts (robot exists, endpoints parse with ports in
0-65535, plain TCP only with --insecure, certificate files present and belonging together);
`cli()` parses with tyro and turns any `ArPuppeteerError` into one line on stderr and exit 2.
Light imports only: `ar-puppeteer follower --help` must not pull in viser.
"""

from __future__ import annotations

import logging
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.security import endpoints as eps
from ar_puppeteer.security.pki import Credentials, CredentialsError, find_credentials

DEFAULT_ENDPOINT = "127.0.0.1:7447"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
T = TypeVar("T")


@dataclass(frozen=True, kw_only=True)
class RobotOptions:
    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""

    def check_robot(self):
        """The robot's config and its keys (ConfigError listing valid robots otherwise)."""
        from ar_puppeteer.core.config import load_robot
        from ar_puppeteer.wire.keys import Keys

        robot = load_robot(self.robot)
        return robot, Keys(self.prefix, robot.name)

    def pair(self):
        """The bimanual config when `--robot` names one (urdf/pairs/<name>.toml), else None."""
        from ar_puppeteer.core.pair import is_pair, load_pair

        return load_pair(self.robot) if is_pair(self.robot) else None


@dataclass(frozen=True)
class Secured:
    """What `check_security` settled: endpoints in zenoh form and what the session presents."""

    endpoints: tuple[str, ...]
    role: str
    pki: Path | None
    credentials: Credentials | None   # None: plain TCP (--insecure), or checked files

    @property
    def tls(self) -> bool:
        return self.credentials is not None

    def link(self, mode: str = "client", listening: bool = False, **more):
        """The LinkConfig of a session with these endpoints and credentials."""
        from ar_puppeteer.transport.link import LinkConfig

        where = {"listen": self.endpoints} if listening else {"connect": self.endpoints}
        return LinkConfig(mode=mode, role=self.role, pki=self.pki, credentials=self.credentials,
                          **where, **more)


@dataclass(frozen=True, kw_only=True)
class PkiOptions:
    insecure: bool = False
    """allow plain TCP (bare HOST:PORT then means tcp/): no certificates, no access control; anyone who can reach the port can move the arm"""
    pki: Path | None = None
    """certificates made by `ar-puppeteer pair` (default: $XDG_CONFIG_HOME/ar-puppeteer/pki)"""


@dataclass(frozen=True, kw_only=True)
class SecurityOptions(PkiOptions):
    tls_ca: Path | None = None
    """a lab's own CA certificate (PEM), with --tls-cert and --tls-key, instead of --pki"""
    tls_cert: Path | None = None
    """this process's certificate (PEM), issued by --tls-ca, common name = its role"""
    tls_key: Path | None = None
    """the private key (PEM, unencrypted) of --tls-cert"""

    def explicit_credentials(self) -> Credentials | None:
        given = [p for p in (self.tls_ca, self.tls_cert, self.tls_key) if p is not None]
        if not given:
            return None
        if len(given) != 3:
            raise ConfigError("give all of --tls-ca, --tls-cert and --tls-key, or none of them")
        for flag, path in (("--tls-ca", self.tls_ca), ("--tls-cert", self.tls_cert),
                           ("--tls-key", self.tls_key)):
            if not Path(path).is_file():
                raise ConfigError(f"{flag} {path}: no such file")
        return Credentials(Path(self.tls_ca), Path(self.tls_cert), Path(self.tls_key))

    def check_security(self, role: str, endpoints, listening: bool = False) -> Secured:
        """Resolved endpoints and checked credentials for `role`; ConfigError (one line) when
        something would fail later: plain TCP without --insecure, certificates missing, not
        matching their key or CA, or of another role."""
        resolved = eps.resolve(endpoints, self.insecure, listening,
                               "listen endpoint" if listening else "endpoint")
        if listening:
            for text in resolved:
                ep = eps.parse(text)
                if ep.port and ep.scheme != "quic" and port_taken(ep.host, ep.port):   # quic: UDP
                    raise ConfigError(f"listen endpoint {ep}: the port is in use (another "
                                      "follower?): stop it or pick another --listen port")
        creds = None
        if eps.uses_tls(resolved):
            explicit = self.explicit_credentials()
            if self.pki is not None and not Path(self.pki).is_dir():
                raise ConfigError(f"--pki {self.pki}: no such directory (run `ar-puppeteer pair "
                                  f"--dir {self.pki}`)")
            try:
                if explicit is not None:
                    cn = explicit.check()
                    if cn != role:
                        raise CredentialsError(f"--tls-cert {explicit.cert} has common name '{cn}'; "
                                               f"this process needs a '{role}' certificate (the "
                                               "follower's access control goes by that name)")
                    creds = explicit
                else:
                    creds = find_credentials(role, self.pki)
            except CredentialsError as exc:
                raise ConfigError(str(exc)) from None
        return Secured(resolved, role, self.pki, creds)


@dataclass(frozen=True, kw_only=True)
class ConnectOptions:
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """the follower's router: tls/HOST:PORT (a bare HOST:PORT is tls/, or tcp/ with --insecure)"""


@dataclass(frozen=True, kw_only=True)
class LogOptions:
    log_level: str = "INFO"
    """DEBUG, INFO, WARNING or ERROR"""

    def setup_logging(self) -> None:
        level = self.log_level.upper()
        if level not in LOG_LEVELS:
            raise ConfigError(f"--log-level {self.log_level!r} is not one of {', '.join(LOG_LEVELS)}")
        logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def check_port(flag: str, port: int) -> int:
    if not 0 <= port <= 65535:
        raise ConfigError(f"{flag} {port} is outside 0-65535")
    return port


def port_taken(host: str, port: int) -> bool:
    """Whether a TCP listener on host:port would fail right now because another socket listens
    there. The probe reuses the address (SO_REUSEADDR), as every server socket of ours does
    (asyncio's servers, zenoh's listener): connections of a stopped process that linger in
    TIME-WAIT for up to a minute do not count, a live listener still does (Linux refuses the
    bind while any socket listens on that address and port)."""
    import errno
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:   # another error (no such address here) is the server's to report
            return exc.errno == errno.EADDRINUSE
    return False


def check_positive(flag: str, value: float, upper: float | None = None) -> float:
    import math

    if not (math.isfinite(value) and value > 0 and (upper is None or value <= upper)):
        raise ConfigError(f"{flag} {value} must be > 0" + (f" and <= {upper:g}" if upper else ""))
    return value


def check_file(flag: str, path) -> Path:
    if path is None or not Path(path).is_file():
        raise ConfigError(f"{flag} {path}: no such file")
    return Path(path)


_RULE = set("╭╮╰╯│─┌┐└┘├┤- ")


def _one_line(rendered: str, prog: str) -> str:
    """tyro's parse error as one line: each block's message (the part between its title and its
    first rule), plus the unrecognized options, without the help text under a flag. tyro draws
    blocks as boxes (╭─ title ─╮ │ text │) on a UTF-8 stream and as a title over `----` rules
    otherwise; both read the same here."""
    rows: list[tuple[str, int, str]] = []         # (kind, indent, text): title, rule or text
    boxed = "╭" in rendered
    for raw in rendered.splitlines():
        line = raw.rstrip().rstrip("│╮╯").rstrip()
        if line.lstrip().startswith("│"):
            line = line.replace("│", " ", 1)
        if not line.strip():
            continue
        if boxed and "╭" in line:
            rows.append(("title", 0, ""))
        elif set(line) <= _RULE:
            rows.append(("rule", 0, ""))
        else:
            rows.append(("text", len(line) - len(line.lstrip()), line.strip()))
    if not boxed:       # a title is a text row right before a rule, outside a block's message
        in_message = False
        for i, (kind, _, _) in enumerate(rows):
            if kind == "rule":
                in_message = not in_message and i > 0 and rows[i - 1][0] == "title"
            elif kind == "text" and not in_message and i + 1 < len(rows) and rows[i + 1][0] == "rule":
                rows[i] = ("title", 0, "")
    parts: list[str] = []
    segments: list[list[tuple[int, str]]] = []
    previous = ""
    for kind, indent, text in rows + [("title", 0, "")]:
        kind, previous = ("skip" if kind == "rule" and previous == "title" else kind), kind
        if kind == "skip":        # the rule under a plain title
            continue
        if kind == "title":
            for j, seg in enumerate(segments):
                if seg and (j == 0 or seg[0][1].startswith("Unrecognized")):
                    base = seg[0][0]
                    parts.append(" ".join(t for ind, t in seg if ind - base < 6))  # not help text
            segments = [[]]
        elif kind == "rule":
            segments.append([])
        elif segments:
            segments[-1].append((indent, text))
    text = "; ".join(parts) or "invalid command line"
    text = re.sub(r"Missing from [^:]*:", "missing", text).replace("Unrecognized options:",
                                                                      "unrecognized option")
    return f"{prog}: {text} (see {prog} --help)"


def cli(cls: type[T], argv: list[str] | None, prog: str, description: str | None = None) -> T:
    """Parse with tyro; a bad command line is one line on stderr and exit 2 (tyro draws a
    multi-line box; `--help` is printed unchanged)."""
    import tyro

    return quiet_parse(prog, lambda: tyro.cli(cls, args=argv, prog=prog, description=description))


def subcommand_cli(commands: dict[str, type], argv: list[str] | None, prog: str, description: str):
    """`cli` for a command with subcommands (`probe state`, `dataset check`)."""
    import tyro

    return quiet_parse(prog, lambda: tyro.extras.subcommand_cli_from_dict(
        commands, args=argv, prog=prog, description=description))


def quiet_parse(prog: str, parse: Callable[[], T]) -> T:
    """Run a tyro parse; turn its boxed error into one line on stderr and exit 2."""
    import contextlib
    import io

    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            opts = parse()
    except SystemExit as exc:
        if exc.code not in (0, None):
            sys.stderr.write(_one_line(box.getvalue(), prog) + "\n")
            sys.stderr.flush()
            raise SystemExit(2) from None
        sys.stderr.write(box.getvalue())
        raise
    sys.stderr.write(box.getvalue())     # warnings, if tyro had any
    return opts


def fail(prog: str, exc: BaseException) -> int:
    """One line on stderr for an error the user can act on; exit code 2."""
    sys.stderr.write(f"{prog}: {exc}\n")
    sys.stderr.flush()
    return 2


def guarded(prog: str, body: Callable[[], int]) -> int:
    """Run `body`; an ArPuppeteerError (bad option, missing file, refused start) -> exit 2."""
    try:
        return int(body() or 0)
    except ArPuppeteerError as exc:
        return fail(prog, exc)
