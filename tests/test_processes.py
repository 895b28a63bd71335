"""Processes that fail cleanly (#10): options are checked before anything starts (one line,
exit 2), signals stop a command within 2 s whatever it is doing, exit codes say what happened."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest
from ar_puppeteer import cli
from ar_puppeteer.apps import demo, leader, record, tune
from ar_puppeteer.apps import follower as follower_app
from ar_puppeteer import client
from ar_puppeteer.recorder import dataset_cli, replay
from ar_puppeteer.security import pki

STOP_S = 2.0
SLACK_S = 1.0   # scheduling on a loaded 2-core machine, on top of the 2 s the processes promise


def test_no_command_or_an_unknown_one_exits_2(capsys):
    assert cli.main([]) == 2
    assert "usage: ar-puppeteer <command>" in capsys.readouterr().err
    assert cli.main(["fly"]) == 2
    assert "unknown command 'fly'; valid: demo, leader, follower" in capsys.readouterr().err
    assert cli.main(["--help"]) == 0


@pytest.fixture(scope="module")
def foreign_pair(tmp_path_factory):
    other = tmp_path_factory.mktemp("other-pki")
    pki.pair(other, include_local=False)
    return other


def _cases(pki_dir, foreign, tmp):
    own = pki.default_dir()
    return [
        (demo.main, ["--port", "70000"], "--port 70000 is outside 0-65535"),
        (demo.main, ["--follower-port", "-1"], "--follower-port -1 is outside 0-65535"),
        (leader.main, ["--xr-port", "65536"], "--xr-port 65536 is outside 0-65535"),
        (follower_app.main, ["--listen", "tls/127.0.0.1:70000"], "port 70000 is outside 0-65535"),
        (follower_app.main, ["--listen", "tcp/0.0.0.0:7447"], "refusing to listen on tcp/0.0.0.0:7447 without TLS"),
        (follower_app.main, ["--listen", "udp/127.0.0.1:7447"], "protocol 'udp' is not one of tls, quic, tcp"),
        (leader.main, ["--connect", "tcp/127.0.0.1:7447"], "is plain TCP: use tls/"),
        (leader.main, ["--cert", str(tmp / "nope.pem"), "--key", str(tmp / "nope.key")], "no such file"),
        (leader.main, ["--cert", str(own / "leader.crt"), "--key", str(own / "viewer.key")],
         "does not belong to the certificate"),
        (record.main, ["--root", str(tmp / "ds"), "--tls-ca", str(own / "ca.crt"), "--tls-cert",
                       str(own / "viewer.crt"), "--tls-key", str(own / "viewer.key")],
         "has common name 'viewer'; this process needs a 'recorder' certificate"),
        (record.main, ["--root", str(tmp / "ds"), "--tls-ca", str(foreign / "ca.crt"),
                       "--tls-cert", str(own / "recorder.crt"), "--tls-key", str(own / "recorder.key")],
         "was not issued by the CA"),
        (record.main, ["--root", str(tmp / "ds"), "--pki", str(tmp / "nowhere")], "no such directory"),
        (client.main, ["state", "--tls-cert", str(own / "viewer.crt")], "give all of --tls-ca"),
        (client.main, ["step", "--joint", "9"], "--joint 9 must be 1..7"),
        (replay.main, [str(tmp / "no-dataset")], "no-dataset"),
        (follower_app.main, ["--robot", "nope"], "unknown robot 'nope'"),
    ]


def test_bad_options_one_line_exit_2_before_anything_starts(capfd, pki_dir, foreign_pair, tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    cases = _cases(pki_dir, foreign_pair, tmp_path) + [
        (leader.main, ["--xr-port", str(port)], f"headset server port 127.0.0.1:{port} is in use"),
        (demo.main, ["--xr-port", str(port)], f"headset server port 127.0.0.1:{port} is in use"),
        (demo.main, ["--follower-port", str(port)], f"--follower-port {port} is in use"),
    ]
    with taken:
        _check_cases(capfd, cases)
    assert not (tmp_path / "ds").exists(), "a refused recorder created its dataset"


def _check_cases(capfd, cases):
    for main, args, message in cases:
        t0 = time.monotonic()
        code = main(args)
        out = capfd.readouterr()
        lines = [line for line in out.err.splitlines() if line.strip()]
        assert code == 2, (args, out.err)
        assert len(lines) == 1 and message in lines[0], (args, out.err)
        assert time.monotonic() - t0 < 10.0, f"{args}: validation took {time.monotonic() - t0:.1f} s"


def test_credentials_missing_say_how_to_pair(capfd, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))   # a machine that never paired
    assert follower_app.main([]) == 2
    err = capfd.readouterr().err
    assert "no 'follower' credentials" in err and "ar-puppeteer pair" in err and "--insecure" in err


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ar_puppeteer", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _stopped_within(proc: subprocess.Popen, sig: int) -> tuple[int, float]:
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        code = proc.wait(STOP_S + SLACK_S + 5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return code, time.monotonic() - t0


def _wait_line(proc: subprocess.Popen, text: str, timeout_s: float = 90.0) -> str:
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return "".join(seen)
    proc.kill()
    raise AssertionError(f"no '{text}' in:\n{''.join(seen)}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_follower_starting_up_stops_at_once(sig, free_port):
    proc = _spawn("follower", "--listen", f"tls/127.0.0.1:{free_port}")
    time.sleep(1.0)   # importing, loading the robot: nothing to save yet
    code, took = _stopped_within(proc, sig)
    assert took < STOP_S + SLACK_S, (code, took, proc.stdout.read())


def test_leader_waiting_for_its_follower_stops_on_sigint_and_sigterm(free_port):
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc = _spawn("leader", "--port", str(free_port), "--xr-port", "0",
                      "--connect", f"tls/127.0.0.1:{free_port}")   # nobody listens there
        _wait_line(proc, "leader ready")
        code, took = _stopped_within(proc, sig)
        assert code == 0 and took < STOP_S + SLACK_S, (sig, code, took)


def test_recorder_and_probe_stop_on_signals(tmp_path, follower_proc):
    f = follower_proc()
    rec = _spawn("record", "--root", str(tmp_path / "ds"), "--connect", f.endpoint)
    _wait_line(rec, "recorder ready")
    code, took = _stopped_within(rec, signal.SIGTERM)
    assert code == 0 and took < STOP_S + SLACK_S, (code, took, rec.stdout.read())
    probe = _spawn("probe", "step", "--connect", f.endpoint, "--duration-s", "30", "--delta", "0.01")
    time.sleep(1.5)
    code, took = _stopped_within(probe, signal.SIGINT)
    assert took < STOP_S + SLACK_S and code != 0


def test_follower_port_taken_fails_at_once_naming_it(follower_proc):
    f = follower_proc()
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer", "follower", "--listen", f.endpoint],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.strip().splitlines() == [
        f"ar-puppeteer follower: listen endpoint {f.endpoint}: the port is in use (another "
        "follower?): stop it or pick another --listen port"], out.stderr


@pytest.mark.parametrize("main, args, line", [
    (demo.main, ["--bogus"], "ar-puppeteer demo: unrecognized option --bogus "
     "(see ar-puppeteer demo --help)"),
    (demo.main, ["--port", "abc"], "ar-puppeteer demo: Error parsing --port: invalid literal for "
     "int() with base 10: 'abc' (see ar-puppeteer demo --help)"),
    (record.main, [], "ar-puppeteer record: missing --root PATH (see ar-puppeteer record --help)"),
    (tune.main, ["--bogus"], "ar-puppeteer tune: unrecognized option --bogus (see ar-puppeteer tune --help)"),
    (dataset_cli.main, ["check"], "ar-puppeteer dataset: missing PATH (see ar-puppeteer dataset --help)"),
    (client.main, ["state", "--nope"], "ar-puppeteer probe: unrecognized option --nope "
     "(see ar-puppeteer probe --help)"),
    (follower_app.main, ["--backend", "franky"], "ar-puppeteer follower: missing --robot-ip STR "
     "(see ar-puppeteer follower --help)"),
    (replay.main, [], "ar-puppeteer replay: missing PATH (see ar-puppeteer replay --help)"),
])
def test_a_bad_command_line_is_one_line_and_exit_2(capfd, main, args, line):
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    out = capfd.readouterr()
    assert out.err.splitlines() == [line] and out.out == ""


def test_port_probe_ignores_time_wait_but_not_a_listener():
    """A stopped server's accepted connection, closed by the server first, lingers in
    TIME-WAIT on the server's port: that port is free for a new listener; a live one is not."""
    from ar_puppeteer.apps.options import port_taken

    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]
    assert port_taken("127.0.0.1", port)
    client = socket.create_connection(("127.0.0.1", port))
    conn, _ = server.accept()
    conn.close()                       # the server side closes first: its end goes TIME-WAIT
    client.recv(1)
    client.close()
    server.close()
    assert not port_taken("127.0.0.1", port)
