"""Benchmark of the leader -> follower link and the follower's control loop.

    /work/venv/bin/python bench/link.py [--seconds 4]

Two follower nodes run in this process (the real `FollowerNode`: its zenoh router, its 1 kHz
loop), one listening with mutual TLS and access control (the default, certificates from a
throwaway `pair` in a temp directory), one on plain TCP (`--insecure`), so each command callback
gives the reception time. A child process plays the leader: it connects to both in client mode
and streams valid commands at 50, 100 and 500 Hz, alternating TLS and TCP at each rate (a stall
of the loaded machine hits both alike), then the same rates as plain UDP datagrams to a socket in
this process (the floor, same machine, same run). One-way latency = reception `time.time_ns()` -
the sender's stamp (one clock). The leader stamps before CDR-encoding, as
`CommandPublisher.send` does, so the zenoh figures include the encode.

Every command is tagged with its binding's key (wire/auth.py), so the latencies include signing
and verifying; the table also gives that cost alone (sign and verify, us per command, against
the untagged attachment's encode / decode). Every row carries the load average when its figure
was measured (quiet machine: < 2).

Also, on the TLS link: command QoS variants at 500 Hz, the control step's cost against its floor
(one ABA call), the 1 kHz overrun rate, watchdog reaction (last command -> holding) and
liveliness loss after SIGKILL of a follower subprocess and of the leader child.
"""

from __future__ import annotations

import argparse
import hmac
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

UDP_FMT = struct.Struct("<IQq")   # phase index, seq, stamp_ns
RATES = (50, 100, 500)
LINKS = ("tls", "tcp")
QOS = {  # name -> (congestion control, express)
    "drop+express": ("DROP", True),
    "block+express": ("BLOCK", True),
    "drop, batched": ("DROP", False),
}


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- leader child
def child(endpoints: dict[str, str], udp_port: int, seconds: float, pki_dir: str) -> int:
    import zenoh
    from ar_puppeteer.client import FollowerClient

    def pace(rate, fn):
        period, start = 1.0 / rate, time.monotonic()
        deadline, n = start, 0
        while time.monotonic() - start < seconds:
            fn()
            n += 1
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))
        return n

    clients = {kind: FollowerClient(ep, pki=pki_dir) for kind, ep in endpoints.items()}
    fc = clients["tls"]
    targets = {}
    for kind, c in clients.items():
        s = c.wait_for_state(10.0)
        targets[kind] = (s.q.copy(), s.gripper_m)
        for _ in range(20):          # bind, and let the subscription settle before measuring
            c.send(*targets[kind])
            time.sleep(0.01)
    q, g = targets["tls"]
    print(json.dumps({"ready": True, "sender": fc.sender_hex}), flush=True)
    time.sleep(0.3)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i, rate in enumerate(RATES):
        for kind, c in clients.items():
            first = c.last_seq + 1
            n = pace(rate, lambda c=c, kind=kind: c.send(*targets[kind]))
            print(json.dumps({"phase": f"{kind} {rate}", "first": first, "last": c.last_seq,
                              "sent": n}), flush=True)
            time.sleep(0.4)
        seq = [0]

        def send_udp(i=i):
            seq[0] += 1
            udp.sendto(UDP_FMT.pack(i, seq[0], time.time_ns()), ("127.0.0.1", udp_port))
        n = pace(rate, send_udp)
        print(json.dumps({"phase": f"udp {rate}", "index": i, "sent": n}), flush=True)
        time.sleep(0.2)
    clients["tcp"].close()
    pubs = {name: fc.session.declare_publisher(
        fc.keys.command, priority=zenoh.Priority.REAL_TIME,
        congestion_control=getattr(zenoh.CongestionControl, cc), express=express)
        for name, (cc, express) in QOS.items()}
    slices = {name: [] for name in QOS}
    whole = seconds
    seconds = whole / 4
    for _round in range(4):      # interleaved slices, so a stall does not hit one variant only
        for name, pub in pubs.items():
            first = fc.last_seq + 1

            def send_variant(pub=pub):
                t = time.time_ns()
                payload = fc.encode_command(q, g, stamp_ns=t)
                pub.put(payload, attachment=fc.make_attachment(stamp_ns=t, payload=payload))
            n = pace(500, send_variant)
            slices[name].append((first, fc.last_seq, n))
            time.sleep(0.05)
    seconds = whole
    for name, pub in pubs.items():
        pub.undeclare()
        print(json.dumps({"phase": f"qos {name}", "slices": slices[name]}), flush=True)
    time.sleep(0.4)
    for _ in range(5):           # bursts: each end is a watchdog sample
        for _ in range(20):
            fc.send(q, g)
            time.sleep(0.01)
        time.sleep(0.35)
    print(json.dumps({"phase": "done"}), flush=True)
    time.sleep(60)               # wait to be SIGKILLed (liveliness loss of a leader)
    return 0


# ---------------------------------------------------------------- helpers
def pct(values, p):
    return float(np.percentile(values, p)) if len(values) else float("nan")


class Table:
    def __init__(self):
        self.rows = []

    def add(self, metric, value, floor=None, target=None, ok=None, unit="", load=None):
        """`load`: the 1-minute load average when the figure was measured (default: now)."""
        ratio = "" if floor in (None, 0) or value is None else f"{value / floor:.1f}x"
        load = os.getloadavg()[0] if load is None else load
        self.rows.append((metric, _fmt(value, unit), _fmt(floor, unit), ratio, target or "",
                          "" if ok is None else ("ok" if ok else "MISS"), f"{load:.2f}"))

    def print(self):
        head = ("metric", "measured", "floor", "ratio", "target", "", "load")
        widths = [max(len(str(r[i])) for r in [head, *self.rows]) for i in range(7)]
        line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))
        print(line(head))
        print("  ".join("-" * w for w in widths))
        for r in self.rows:
            print(line(r))


def _fmt(v, unit):
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    return f"{v:.3g} {unit}".strip() if isinstance(v, float) else f"{v} {unit}".strip()


# ---------------------------------------------------------------- parent
def _best_us(fn, n=1000, repeats=5):
    """Best of `repeats` runs of `n` calls, in us per call: the least disturbed by preemption."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def command_auth_cost():
    """The per-command cost of the binding's tag (wire/auth.py): signing as `CommandPublisher`
    does (floor: the untagged attachment), verifying as the follower does (floor: decoding the
    attachment), and the follower's whole check of one valid command, tag included."""
    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.follower.validation import CommandValidator, ValidationConfig
    from ar_puppeteer.wire import joint_state
    from ar_puppeteer.wire.attachment import Attachment
    from ar_puppeteer.wire.auth import command_tag_ok

    robot = load_robot("panda")
    model = RobotModel(robot)
    boot, sender_hex = "b" * 32, "a" * 32
    v = CommandValidator(robot, model, ValidationConfig(max_step_rad=0.25, max_command_age_s=1e9),
                         boot_id=boot)
    key = v.bind(json.dumps({"v": 1, "boot_id": boot, "sender": sender_hex, "seq": 0}).encode(),
                 0.0).key
    sender, q = bytes.fromhex(sender_hex), model.q_rest
    stamp = time.time_ns()
    payload = joint_state.encode_fields(robot.joint_names, q.tolist() + [0.02], (), (), stamp)
    raw = Attachment.signed(1, stamp, sender, payload, key)
    sign_us = _best_us(lambda: Attachment.signed(1, stamp, sender, payload, key), 5000)
    header = raw[:36]
    hmac_us = _best_us(lambda: hmac.digest(key, header + payload, "sha256")[:16], 5000)
    encode_us = _best_us(lambda: Attachment(1, stamp, sender).encode(), 5000)
    att = Attachment.decode(raw)
    verify_us = _best_us(lambda: command_tag_ok(key, att.header, payload, att.tag), 5000)
    decode_us = _best_us(lambda: Attachment.decode(raw), 5000)
    seq = [0]
    refs = (q,)

    def check():
        seq[0] += 1
        return v.check(payload, Attachment.signed(seq[0], stamp, sender, payload, key), stamp,
                       1.0, refs)
    assert check().ok
    check_us = _best_us(check, 2000) - sign_us
    return sign_us, encode_us, verify_us, decode_us, check_us, hmac_us


def control_step_cost():
    """Controller.step in a tight loop (sim backend, no zenoh) vs its floor: one ABA call.

    Commands arrive at 50 Hz as in a session (set_target runs on the zenoh thread, not in the
    loop). The sim plant's own share (SimBackend.apply_command: ABA + integration + gripper)
    is timed apart: on a real arm that part is physics, not follower code.
    """
    import pinocchio as pin
    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.follower.controller import Controller
    from ar_puppeteer.follower.sim import SimBackend

    robot = load_robot("panda")
    model = RobotModel(robot)
    sim = SimBackend(model)
    ctl = Controller(sim, robot.follower)
    clock = [0.0, 0]
    target = model.q_rest + 0.01
    ctl.start(sim.connect(), 0.0)

    def one_tick():
        clock[0] += 1e-3
        clock[1] += 1
        if clock[1] % 20 == 0:
            ctl.set_target(target, 0.02, clock[0])
        ctl.step(clock[0])
    step_us = _best_us(one_tick)
    tau = [0.0] * model.nq
    q_target = target.tolist()
    plant_us = _best_us(lambda: sim.apply_command(tau, q_target, 0.02, 1e-3))
    d = sim.dynamics
    dyn_us = _best_us(lambda: d.step(tau, 1e-3))
    q, v, t = d.q, d.qdot, np.zeros(model.nq)
    aba_us = _best_us(lambda: pin.aba(d.model, d.data, q, v, t))
    return step_us, plant_us, dyn_us, aba_us


def _lat(arr, first, last):
    sel = arr[(arr[:, 0] >= first) & (arr[:, 0] <= last)]
    return (sel[:, 2] - sel[:, 1]) / 1e3, len(np.unique(sel[:, 0]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=4.0, help="per rate, link and QoS variant")
    ap.add_argument("--child", nargs=4, metavar=("TLS", "TCP", "UDP_PORT", "PKI"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        tls, tcp, udp_port, pki_dir = args.child
        return child({"tls": tls, "tcp": tcp}, int(udp_port), args.seconds, pki_dir)

    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.follower.node import FollowerNode, FollowerOptions
    from ar_puppeteer.security import pki

    pki_dir = tempfile.mkdtemp(prefix="bench-link-pki-")
    pki.pair(pki_dir, include_local=False, hosts=["127.0.0.1"])
    endpoints = {kind: f"{kind}/127.0.0.1:{_free_port()}" for kind in LINKS}
    recv: dict[str, list] = {kind: [] for kind in LINKS}   # seq, stamp_ns, recv_ns, accepted

    def on_command(kind):
        def record(verdict, recv_ns):
            a = verdict.attachment
            if a is not None:
                recv[kind].append((a.seq, a.stamp_ns, recv_ns, verdict.ok))
        return record

    udp_recv: list[tuple[int, int, int, int]] = []
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.2)
    stop = threading.Event()

    def udp_loop():
        while not stop.is_set():
            try:
                data = udp.recv(64)
            except socket.timeout:
                continue
            now = time.time_ns()
            i, seq, stamp = UDP_FMT.unpack(data)
            udp_recv.append((i, seq, stamp, now))

    holds: list[float] = []
    nodes = {kind: FollowerNode(FollowerOptions(listen=(ep,), insecure=kind == "tcp", pki=pki_dir),
                                on_command=on_command(kind)) for kind, ep in endpoints.items()}
    for n in nodes.values():
        n.start()
    node = nodes["tls"]
    threading.Thread(target=udp_loop, daemon=True).start()

    def watch_holds():
        c, seen = node.controller, node.controller.hold_since_s
        while not stop.is_set():
            h = c.hold_since_s
            if h != seen and c.holding and c.last_valid_s > float("-inf"):
                holds.append(h - c.last_valid_s)
                seen = h
            time.sleep(0.002)
    threading.Thread(target=watch_holds, daemon=True).start()

    phases = {}
    leader = subprocess.Popen([sys.executable, __file__, "--seconds", str(args.seconds), "--child",
                               endpoints["tls"], endpoints["tcp"], str(udp.getsockname()[1]), pki_dir],
                              stdout=subprocess.PIPE, text=True)
    ticks0 = overruns0 = busy0 = 0
    sender = None
    try:
        for line in leader.stdout:
            msg = json.loads(line)
            if msg.get("ready"):
                sender = msg["sender"]
                c = node.controller
                ticks0, overruns0, busy0, sub0 = c.ticks, c.overruns, c.busy_s, c.substeps
                t_run0 = time.monotonic()
                continue
            if msg["phase"] == "done":
                break
            phases[msg["phase"]] = {**msg, "load": os.getloadavg()[0]}
        c = node.controller
        ticks, overruns, busy, subs = c.ticks - ticks0, c.overruns - overruns0, c.busy_s - busy0, c.substeps - sub0
        run_s = time.monotonic() - t_run0
        # leader liveliness loss: SIGKILL the child, wait for its token to leave the follower
        t_kill = time.monotonic()
        leader.send_signal(signal.SIGKILL)
        leader_loss_s = None
        while time.monotonic() - t_kill < 5.0:
            if sender not in node.validator.binding.alive_tokens:
                leader_loss_s = time.monotonic() - t_kill
                break
            time.sleep(0.0005)
    finally:
        if leader.poll() is None:
            leader.kill()
        leader.wait(5)
        stop.set()
        for n in nodes.values():
            n.stop()

    table = Table()
    arrs = {kind: np.array(r, dtype=np.int64) if r else np.zeros((0, 4), np.int64)
            for kind, r in recv.items()}
    for i, rate in enumerate(RATES):
        lat = {}
        for kind in LINKS:
            ph = phases[f"{kind} {rate}"]
            lat[kind], got = _lat(arrs[kind], ph["first"], ph["last"])
            lat[kind + " lost"] = ph["sent"] - got
            lat[kind + " sent"] = ph["sent"]
        u = np.array([r for r in udp_recv if r[0] == i], dtype=np.int64)
        ulat_us = (u[:, 3] - u[:, 2]) / 1e3 if len(u) else np.zeros(0)
        usent = phases[f"udp {rate}"]["sent"]
        tls50, tls99 = pct(lat["tls"], 50), pct(lat["tls"], 99)
        tcp50, tcp99 = pct(lat["tcp"], 50), pct(lat["tcp"], 99)
        load = phases[f"tls {rate}"]["load"]
        table.add(f"command latency p50 @ {rate} Hz, mTLS (floor: tcp)", tls50, tcp50, "<= 500 us",
                  tls50 <= 500, "us", load=load)
        table.add(f"command latency p99 @ {rate} Hz, mTLS (floor: tcp)", tls99, tcp99, "<= 3000 us",
                  tls99 <= 3000, "us", load=load)
        table.add(f"  plain tcp p50 / p99 @ {rate} Hz (floor: udp)", tcp50, pct(ulat_us, 50), "", None, "us")
        table.add(f"  plain tcp p99 @ {rate} Hz (floor: udp)", tcp99, pct(ulat_us, 99), "", None, "us")
        lost = lat["tls lost"]
        table.add(f"lost @ {rate} Hz, mTLS (of {lat['tls sent']})", lost, None,
                  "0 @ 500 Hz" if rate == 500 else "", lost == 0 if rate == 500 else None)
        table.add(f"  lost plain tcp / udp floor @ {rate} Hz (of {lat['tcp sent']} / {usent})",
                  f"{lat['tcp lost']} / {usent - len(u)}")
    arr = arrs["tls"]
    for name in QOS:
        lat_us, lost = [], 0
        for first, last, sent in phases[f"qos {name}"]["slices"]:
            sel_lat, got = _lat(arr, first, last)
            lat_us.extend(sel_lat)
            lost += sent - got
        table.add(f"qos {name} @ 500 Hz p50/p99/lost (mTLS)",
                  f"{pct(lat_us, 50):.0f}/{pct(lat_us, 99):.0f} us/{lost}")
    for kind in LINKS:
        rejected = sum(1 for r in recv[kind] if not r[3])
        reasons = {k: v for k, v in nodes[kind].rejected.items() if v}
        table.add(f"commands rejected, {kind} (VM stalls -> stale)", f"{rejected} {reasons or ''}".strip())

    sign_us, encode_us, verify_us, decode_us, check_us, hmac_us = command_auth_cost()
    table.add("command tag: sign (floor: untagged attachment)", sign_us, encode_us, "a few us",
              sign_us <= 10, "us")
    table.add("command tag: verify (floor: attachment decode)", verify_us, decode_us, "a few us",
              verify_us <= 10, "us")
    table.add("  whole command check with the tag (floor: verify)", check_us, verify_us, "", None, "us")
    table.add("  HMAC-SHA256 of the same bytes (floor: our sign)", hmac_us, sign_us, "", None, "us")
    step_us, plant_us, dyn_us, aba_us = control_step_cost()
    table.add("control step (isolated, best of 5)", step_us, aba_us, "<= 10 us", step_us <= 10, "us")
    table.add("  of which the sim plant (apply_command)", plant_us, aba_us, "", None, "us")
    table.add("    of which ArmDynamics.step", dyn_us, aba_us, "", None, "us")
    table.add("  the controller's own work", step_us - plant_us, aba_us, "<= 10 us on a real arm",
              step_us - plant_us <= 10, "us")
    per_tick = busy / max(ticks, 1) * 1e6
    table.add("control tick in the node (under load)", per_tick, aba_us, "", None, "us")
    table.add("loop rate measured", ticks / run_s, None, "1000 Hz", None, "Hz")
    rate_over = overruns / max(ticks, 1) * 100
    table.add("1 kHz overruns (> 1.5 periods)", rate_over, None, "< 2 %", rate_over < 2, "%")
    table.add("  substeps per tick", subs / max(ticks, 1))
    wd = np.array(holds) * 1e3
    wd_target = node.controller.watchdog_s * 1e3
    table.add(f"watchdog reaction p50/max (n={len(wd)})", f"{pct(wd, 50):.1f}/{wd.max() if len(wd) else float('nan'):.1f} ms",
              None, f"<= 100 ms (watchdog_s {wd_target:.0f} ms)",
              bool(len(wd)) and wd.max() <= 100.0)
    table.add("leader token loss after SIGKILL", None if leader_loss_s is None else leader_loss_s * 1e3,
              None, "", None, "ms")

    # follower token loss after SIGKILL of a follower subprocess
    losses = []
    env = {**os.environ, "XDG_CONFIG_HOME": tempfile.mkdtemp(prefix="bench-link-cfg-")}
    for _ in range(3):
        ep = f"tls/127.0.0.1:{_free_port()}"
        proc = subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen", ep,
                                 "--pki", pki_dir], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, env=env)
        try:
            with FollowerClient(ep, leader_token=False, connect_timeout_s=30.0, pki=pki_dir) as fc:
                fc.wait_follower_alive(True, 30.0)
                time.sleep(0.2)
                t0 = time.monotonic()
                proc.kill()
                fc.wait_follower_alive(False, 5.0)
                losses.append((fc.follower_alive_changed_s - t0) * 1e3)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(5)
    table.add("follower token loss after SIGKILL (max of 3)", max(losses), None, "", None, "ms")
    print(f"\nar-puppeteer link benchmark ({os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}), "
          f"{args.seconds:g} s per phase\n")
    table.print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
