"""`ar-puppeteer demo` and `ar-puppeteer leader` as real processes.

The demo must come up by itself, supervise its sim follower (a killed follower is restarted and
the leader recovers), and leave nothing running when stopped. The leader warns when its UI
listens on all interfaces.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys


class Proc:
    """A subprocess whose merged output is collected by a reader thread."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            with self._lock:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))

    def text(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def wait_for(self, pattern: str, timeout_s: float, start: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                tail = "\n".join(self.lines[start:])
            m = re.search(pattern, tail)
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no /{pattern}/ within {timeout_s} s; output:\n{self.text()}")

    def n_lines(self) -> int:
        with self._lock:
            return len(self.lines)

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
                return None
        return self.proc.returncode


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def _leader_status(endpoint: str, keys: Keys, predicate, timeout_s: float) -> dict:
    got: list[dict] = []
    cond = threading.Condition()

    def on_status(sample: zenoh.Sample) -> None:
        with cond:
            got.append(json.loads(sample.payload.to_bytes()))
            cond.notify_all()

    deadline = time.monotonic() + timeout_s
    while True:  # a just-restarted follower's router may not listen yet
        try:
            session = open_session(LinkConfig(mode="client", connect=(endpoint,), role="viewer"))
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with session as s:
        sub = s.declare_subscriber(keys.leader_status, on_status)
        try:
            with cond:
                while True:
                    if got and predicate(got[-1]):
                        return got[-1]
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise AssertionError(f"leader status never matched; last: "
                                             f"{got[-1] if got else None}")
                    cond.wait(left)
        finally:
            sub.undeclare()


def _aligned(s: dict) -> bool:
    return s["connection"] == "connected" and not s["locked"] and s["streaming"]


def test_demo_supervises_the_follower_and_cleans_up(free_port, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))  # the headset certificate
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))    # the headset meshes
    xr_port = free_port + 1 if free_port < 65000 else free_port - 1
    demo = Proc("demo", "--port", str(free_port), "--xr-port", str(xr_port))
    pids: list[int] = []
    try:
        m = demo.wait_for(r"simulated follower pid (\d+) on (tls/127\.0\.0\.1:\d+)", 60.0)
        pids.append(int(m.group(1)))
        endpoint = m.group(2)
        demo.wait_for(rf"leader ready: open http://127\.0\.0\.1:{free_port}", 60.0)
        demo.wait_for(rf"https://127\.0\.0\.1:{xr_port}/\?token=[\w-]+", 30.0)  # headset page
        assert (tmp_path / "config" / "ar-puppeteer").is_dir()
        keys = Keys()
        st = _leader_status(endpoint, keys, _aligned, 30.0)
        assert st["follower_q"] is not None and st["robot"] == "panda"

        mark = demo.n_lines()
        os.kill(pids[0], signal.SIGKILL)
        demo.wait_for(r"simulated follower exited with code -9; restarting", 10.0, mark)
        m = demo.wait_for(r"simulated follower pid (\d+) on " + re.escape(endpoint), 10.0, mark)
        pids.append(int(m.group(1)))
        assert pids[1] != pids[0]
        # The leader notices, then realigns by itself once the new follower is up (demo only).
        st = _leader_status(endpoint, keys, _aligned, 40.0)
        assert st["commands_sent"] > 0
    finally:
        t0 = time.monotonic()
        code = demo.stop()
        took = time.monotonic() - t0
    assert code == 0, demo.text()
    assert took < 3.0, f"the demo took {took:.1f} s to stop (2 s promised)"
    time.sleep(0.5)
    assert not any(_pid_alive(p) for p in pids), "the demo left a follower running"


def test_second_demo_and_strange_leaders_never_reach_the_demos_follower(free_port, tmp_path,
                                                                        monkeypatch):
    """A second demo asked for the first one's follower port fails at once naming it; a leader
    expecting another follower id never binds it (nor sends it anything); SIGKILL of the demo
    takes its follower with it within 2 s."""
    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.leader.loop import Leader

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))  # first run: the demo pairs
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    demo = Proc("demo", "--port", str(free_port), "--xr-port", "0")
    try:
        m = demo.wait_for(r"simulated follower pid (\d+) on tls/127\.0\.0\.1:(\d+)", 60.0)
        follower_pid, port = int(m.group(1)), m.group(2)
        endpoint = f"tls/127.0.0.1:{port}"
        assert "made certificates in" in demo.text()
        _leader_status(endpoint, Keys(), _aligned, 60.0)
        with FollowerClient(endpoint, role="viewer") as viewer:
            first = viewer.status()
            assert first["follower_id"].startswith("demo-") and first["secure"]
            second = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "demo", "--port",
                                     str(free_port), "--xr-port", "0", "--follower-port", port],
                                    capture_output=True, text=True, timeout=60)
            assert second.returncode == 2
            assert second.stderr.strip().splitlines() == [
                f"ar-puppeteer demo: --follower-port {port} is in use on 127.0.0.1 (another demo or "
                "follower?); use another port, or 0 for a free one"]
            assert "streaming" not in second.stdout and "leader ready" not in second.stdout
            robot = RobotModel.load("panda")
            link = LinkConfig(mode="client", connect=(endpoint,), follower_id="not-this-one")
            with Leader(robot, link, Keys()) as stranger:
                time.sleep(3.0)
                st = stranger.status()
                assert stranger._link.bind_problem and "not the expected 'not-this-one'" in stranger._link.bind_problem
                assert not st.streaming and st.commands_sent == 0
            later = viewer.status()   # (the demo's own leader may have re-bound after a stall)
            assert later["bound_leader"] == first["bound_leader"]
            assert later["binds"]["refused"] == first["binds"]["refused"]
            assert later["rejected"]["sender"] == 0
        demo.proc.kill()
        t0 = time.monotonic()
        while _pid_alive(follower_pid) and time.monotonic() - t0 < 5.0:
            time.sleep(0.02)
        assert not _pid_alive(follower_pid), "the SIGKILLed demo left its follower running"
        assert time.monotonic() - t0 < 3.0   # 2 s promised, plus scheduling on a loaded machine
    finally:
        demo.stop()
        demo.proc.wait(5.0)


def test_leader_warns_when_listening_on_all_interfaces(free_port):
    leader = Proc("leader", "--host", "0.0.0.0", "--port", str(free_port),
                  "--follower", "tls/127.0.0.1:1", "--xr-port", "0")
    try:
        leader.wait_for(r"leader ready: open http://127\.0\.0\.1:\d+", 60.0)
        assert "WARNING: the leader UI listens on all interfaces" in leader.text()
    finally:
        code = leader.stop()
    assert code == 0, leader.text()


def test_leader_rejects_bad_options():
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "leader", "--robot", "nope",
                          "--follower", "tls/127.0.0.1:1"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    assert "unknown robot 'nope'" in out.stderr and "panda" in out.stderr


@pytest.mark.parametrize("cmd", ["leader", "demo"])
def test_help(cmd):
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", cmd, "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for flag in ("--robot", "--prefix", "--host", "--port", "--rate-hz"):
        assert flag in out.stdout
    if cmd == "leader":
        assert "--follower" in out.stdout and "--xr-port" in out.stdout


def _time_wait(port: int) -> int:
    """Sockets in TIME-WAIT whose local port is `port` (/proc/net/tcp, state 06)."""
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if int(cols[1].rsplit(":", 1)[1], 16) == port and cols[3] == "06":
                n += 1
    return n


def _leave_time_wait(port: int) -> None:
    """What a server's closed connection leaves behind on its port: an accepted connection
    that the server side closed first stays in TIME-WAIT for a minute."""
    import socket

    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", port))
        server.listen()
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = server.accept()
        conn.close()
        client.recv(1)
        client.close()


def test_leader_restarts_at_once_on_the_same_ports_after_a_client(free_port, tmp_path,
                                                                   monkeypatch, capfd):
    """After a stop, the ports' closed connections may stay in TIME-WAIT for a minute (which
    side closes first depends on the client); starting again at once must still get both
    ports. Only a live listener blocks one."""
    import ssl
    import urllib.error
    import urllib.request

    from ar_puppeteer.apps import leader as leader_app
    from conftest import free_port as another_port
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    xr_port = another_port()
    args = ("leader", "--port", str(free_port), "--xr-port", str(xr_port),
            "--follower", "tls/127.0.0.1:1")
    ready = rf"leader ready: open http://127\.0\.0\.1:{free_port} "
    first = Proc(*args)
    try:
        first.wait_for(ready, 60.0)
        token = first.wait_for(rf"https://127\.0\.0\.1:{xr_port}/\?token=([\w-]+)", 10.0)[1]
        ctx = ssl.create_default_context()
        ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
        ctx.maximum_version = ssl.TLSVersion.TLSv1_2     # see test_xr_server.tls
        with pytest.raises(urllib.error.HTTPError):      # no token: 403
            urllib.request.urlopen(f"https://127.0.0.1:{xr_port}/", context=ctx, timeout=10)
        urllib.request.urlopen(f"http://127.0.0.1:{free_port}/", timeout=10).read()
        page = connect(f"wss://127.0.0.1:{xr_port}/ws?token={token}", ssl=ctx, open_timeout=30)
        assert json.loads(page.recv(timeout=20))["t"] == "hello"
        first.proc.send_signal(signal.SIGINT)            # a page still connected
        with pytest.raises(ConnectionClosed):
            while True:
                page.recv(timeout=20)
        assert first.proc.wait(10.0) == 0, first.text()
    finally:
        first.stop()
    for port in (free_port, xr_port):
        _leave_time_wait(port)
        assert _time_wait(port) >= 1
    second = Proc(*args)                                 # at once, on the same ports
    try:
        second.wait_for(ready, 60.0)
        second.wait_for(rf"https://127\.0\.0\.1:{xr_port}/\?token=", 10.0)
        assert "in use" not in second.text()
        # A live listener is still refused, at once and in one line.
        capfd.readouterr()
        assert leader_app.main(list(args[1:])) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"headset server port 127.0.0.1:{xr_port} is in use" in err[0]
    finally:
        code = second.stop()
    assert code == 0, second.text()
