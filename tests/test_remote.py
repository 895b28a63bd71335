"""A robot in another building, on one machine: a real follower process at the robot site, the
relay (`ar-puppeteer router`) at the operator site, a shaped link between them (tools/
delay_proxy.py: 80 ms RTT, +-10 ms jitter each way), a real Leader and a scripted operator on
`leader/input` behind the relay. Short runs; `bench/remote.py` runs longer and more shapes."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.tools.delay_proxy import DelayProxy, LinkShape, UdpDelayProxy
from ar_puppeteer.tools.two_sites import TwoSites
from ar_puppeteer.transport.link import LinkConfig, open_session
from waiting import wait_until

WAN = LinkShape(delay_ms=40.0, jitter_ms=10.0)       # 80 ms RTT


def _echo_server(kind: int) -> socket.socket:
    srv = socket.socket(socket.AF_INET, kind)
    srv.bind(("127.0.0.1", 0))

    def serve():
        try:
            if kind == socket.SOCK_DGRAM:
                while True:
                    data, addr = srv.recvfrom(65536)
                    srv.sendto(data, addr)
            srv.listen()
            conn, _ = srv.accept()
            while data := conn.recv(65536):
                conn.sendall(data)
        except OSError:
            pass
    threading.Thread(target=serve, daemon=True).start()
    return srv


def test_the_proxies_delay_hold_on_a_cut_and_drop_udp():
    srv = _echo_server(socket.SOCK_STREAM)
    with DelayProxy(srv.getsockname(), LinkShape(delay_ms=30.0, jitter_ms=5.0)) as wan, \
            socket.create_connection(("127.0.0.1", wan.port), timeout=5.0) as c:
        rtts = []
        for i in range(8):
            t0 = time.perf_counter()
            c.sendall(b"%d" % i)
            assert c.recv(16) == b"%d" % i
            rtts.append(time.perf_counter() - t0)
        assert 0.05 <= min(rtts) and np.median(rtts) < 1.0    # >= 2 x (30 - 5) ms; not "never"
        wan.cut()
        c.sendall(b"held")
        c.settimeout(0.3)
        with pytest.raises(socket.timeout):                   # nothing passes while cut
            c.recv(16)
        wan.restore()
        c.settimeout(5.0)
        assert c.recv(16) == b"held"                          # TCP only stalled
    srv.close()
    usrv = _echo_server(socket.SOCK_DGRAM)
    with UdpDelayProxy(usrv.getsockname(), LinkShape(delay_ms=2.0, loss=0.5)) as lossy, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
        for i in range(60):
            u.sendto(b"%d" % i, ("127.0.0.1", lossy.port))
        u.settimeout(0.3)
        got = 0
        try:
            while got < 60:
                u.recv(16)
                got += 1
        except socket.timeout:
            pass
        assert 5 <= got <= 35 and lossy.dropped >= 25       # each way 50 %: ~25 % come back
    usrv.close()


class Commands:
    """A robot-site viewer counting `command` samples as they arrive there."""

    def __init__(self, session, keys):
        self.times: list[float] = []
        self._sub = session.declare_subscriber(keys.command, lambda _s: self.times.append(time.monotonic()))

    def between(self, t0: float, t1: float) -> list[float]:
        return [t for t in list(self.times) if t0 <= t <= t1]


def test_demo_across_80ms_rtt_streams_without_locks_and_a_cut_locks_and_holds(follower_proc):
    robot = RobotModel.load("panda")
    thr = robot.config.thresholds
    fp = follower_proc()
    with TwoSites(fp.port, WAN) as sites, \
            FollowerClient(fp.endpoint, fp.keys, robot.config, role="viewer") as robot_site:
        leader = Leader(robot, LinkConfig(mode="client", connect=(sites.endpoint,)), fp.keys,
                        LeaderConfig(rate_hz=50.0))
        op = open_session(LinkConfig(mode="client", connect=(sites.endpoint,)))
        arrivals = Commands(robot_site.session, fp.keys)
        leader.start()
        try:
            pub = op.declare_publisher(fp.keys.leader_input)

            def send(pose, grasp=True):
                pub.put(ev.event_to_json(ev.InputEvent(source="far", pose=pose, grasp=grasp)),
                        timestamp=op.new_timestamp())

            wait_until(lambda: not leader.status().locked and leader.status().streaming, 20.0,
                       "the leader aligned and streaming across the relay")
            st0 = leader.status()
            start = pin.SE3(np.eye(3), np.array(st0.ee.position))
            send(start)
            wait_until(lambda: leader.status().sphere == "GRASPED", 5.0, "GRASPED across the relay")
            f0 = robot_site.wait_for_state().q.copy()
            rejected0 = dict(robot_site.status()["rejected"])

            t0 = time.monotonic()
            sent0 = leader.status().commands_sent
            n = 180                                          # 3 s at 60 Hz, 6 cm, smooth ends
            for k in range(n + 1):
                s = 0.5 - 0.5 * np.cos(np.pi * k / n)
                send(pin.SE3(np.eye(3), start.translation + np.array([0.0, 0.06 * s, 0.02 * s])))
                time.sleep(1.0 / 60.0)
            t1 = time.monotonic()
            st1 = leader.status()
            time.sleep(0.3)                                  # the last ones are on their way
            assert st1.lock_events == st0.lock_events and not st1.locked, st1.lock_reasons
            assert st1.sphere == "GRASPED", (st1.sphere, st1.fault_reason)
            # Every command the leader sent during the drag reached the robot site (one way is
            # ~40 ms: count from then on), and the leader kept streaming. The floor only catches
            # "stopped": a starved test machine slows the leader (this process also runs the
            # relay and the proxy), not the link; bench/remote.py measures the rate.
            one_way = WAN.delay_ms / 1e3
            arrived = arrivals.between(t0 + one_way, t1 + one_way + 0.05)
            sent = st1.commands_sent - sent0
            assert len(arrived) >= sent - 3, f"{sent} commands sent, {len(arrived)} arrived"
            rate = len(arrived) / (t1 - t0)
            assert rate >= 5.0, f"commands arrived at {rate:.1f} Hz at the robot site"
            status = robot_site.status()
            assert status["rejected"] == rejected0, "the follower refused commands (stale? step?)"
            assert not status["holding"]
            assert st1.network_rtt_ms is not None and st1.network_rtt_ms >= 0.8 * WAN.rtt_ms
            shown = json.loads(st1.to_json())                 # what leader/status carries
            assert shown["network_rtt_ms"] == st1.network_rtt_ms
            assert shown["stage_lag_ms"]["network"] == pytest.approx(st1.network_rtt_ms / 2)

            # The cable is cut: the leader locks within the state timeout plus the link's delay,
            # and the follower's watchdog holds the arm where it is.
            time.sleep(0.3)
            held_q = robot_site.wait_for_state().q.copy()
            assert np.abs(held_q - f0).max() > 0.02, "the drag moved the arm"
            t_cut = time.monotonic()
            sites.link.cut()
            wait_until(lambda: leader.status().locked, 10.0, "the leader locked after the cut")
            lock_s = time.monotonic() - t_cut
            assert lock_s <= thr.follower_timeout_s + WAN.rtt_ms / 1e3 + 1.0, lock_s
            reasons = leader.status().lock_reasons
            assert any("not answering" in r or "lost" in r for r in reasons), reasons
            hold = robot_site.wait_status(lambda s: s["holding"], 5.0)
            assert hold["status"] == "holding"
            a = robot_site.wait_for_state().q.copy()
            time.sleep(0.3)
            b = robot_site.wait_for_state().q.copy()
            assert np.abs(b - a).max() < 2e-3, "the follower kept moving without commands"

            # The outage outlasts the lease (the sites drop their link), then the cable is back:
            # the relay reconnects by itself, and a realign resumes streaming (a fresh binding).
            wait_until(lambda: not sites.relay.followers(), 10.0, "the link dropped after the lease")
            sites.link.restore()
            wait_until(lambda: sites.relay.followers(), 15.0, "the relay reconnected")
            wait_until(lambda: leader.status().follower_present, 15.0, "fresh states again")
            assert leader.status().locked, "a lock latches until the operator realigns"
            pub.put(ev.event_to_json(ev.InputEvent(source="far", realign=True)))
            pub.put(ev.event_to_json(ev.InputEvent(source="far", realign=False)))
            wait_until(lambda: not leader.status().locked and leader.status().streaming, 15.0,
                       "streaming again after the realign")
            accepted = robot_site.status()["commands_accepted"]
            robot_site.wait_status(lambda s: s["commands_accepted"] > accepted + 10
                                   and not s["holding"], 10.0)   # the follower follows again
        finally:
            leader.stop()
            op.close()
