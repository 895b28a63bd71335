"""`ar-puppeteer pair`: make (or reuse) the certificates every session presents.

    ar-puppeteer pair                                    # this machine: CA + every role
    ar-puppeteer pair --host robot-pc --host 192.168.1.20   # also name the robot PC
    ar-puppeteer pair --export follower --to robot-pki   # the robot PC's files, to copy
    ar-puppeteer pair --relay-host ops-gw.example.org    # name the operator site's router

Run it on the machine you operate from. The follower's certificate must name every address the
follower is dialled at (a leader checks it), so pass the robot PC's host name and IPs with
`--host`, then copy its set (`--export follower`: ca.crt, follower.crt, follower.key; never the
CA key) to the robot PC's `~/.config/ar-puppeteer/pki/`. Later runs reuse what is still valid
and re-issue only what changed; `--force` starts a new CA (every machine then needs new files).
For a robot in another building, the operator site's router (`ar-puppeteer router`) holds the
`relay` certificate, which names this machine and every `--relay-host` (docs/remote.md).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.apps.options import cli, fail
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.security import pki


@dataclass(frozen=True, kw_only=True)
class PairOptions:
    """Make the local CA and one certificate per role (follower, leader, recorder, viewer, camera, relay)."""

    dir: Path | None = None
    """PKI directory (default: $XDG_CONFIG_HOME/ar-puppeteer/pki)"""
    host: tuple[str, ...] = ()
    """extra host names / IPs (v4 or v6) the follower is reached at, e.g. the robot PC's"""
    relay_host: tuple[str, ...] = ()
    """extra host names / IPs the operator site's router (`ar-puppeteer router`) is reached at"""
    local: bool = True
    """also put this machine's own names and addresses in the follower's and the relay's certificates"""
    force: bool = False
    """start over with a new CA (every machine then needs the new files)"""
    export: str | None = None
    """copy the files one role needs (e.g. follower) to --to, for another machine"""
    to: Path | None = None
    """destination directory for --export"""


def main(argv: list[str] | None = None) -> int:
    prog = "ar-puppeteer pair"
    opts = cli(PairOptions, argv, prog)
    try:
        if opts.export is not None:
            if opts.to is None:
                raise ConfigError("--export needs --to DIR")
            written = pki.export(opts.export, opts.to, opts.dir)
            print(f"wrote {', '.join(str(p) for p in written)}\n"
                  f"copy them to the {opts.export} machine's ~/.config/ar-puppeteer/pki/, e.g.\n"
                  f"  ssh ROBOT-PC 'mkdir -p -m 700 ~/.config/ar-puppeteer/pki' && "
                  f"scp -p {opts.to}/* ROBOT-PC:.config/ar-puppeteer/pki/")
            return 0
        report = pki.pair(opts.dir, hosts=opts.host, force=opts.force, include_local=opts.local,
                          relay_hosts=opts.relay_host)
    except ArPuppeteerError as exc:
        return fail(prog, exc)
    except OSError as exc:
        return fail(prog, exc)
    print(f"PKI in {report.directory}")
    if report.made:
        print(f"  made:   {', '.join(report.made)}")
    if report.reused:
        print(f"  reused: {', '.join(report.reused)}")
    print(f"  the follower's certificate names: {', '.join(report.follower_names + report.follower_ips)}")
    print(f"  the relay's certificate names:    {', '.join(report.relay_names + report.relay_ips)}")
    print("Next, for a robot PC: ar-puppeteer pair --export follower --to robot-pki, copy it "
          "there (README, real robot)")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
