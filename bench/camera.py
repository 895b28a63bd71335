"""Camera path costs: JPEG, video encoding, and 2 cameras x 30 fps into a recorder's video writer.

Part 1 (in-process, one thread, a lavfi test pattern): CPU ms per frame of JPEG encode and
decode, against the same-run baseline of the RGB -> YUV conversion they contain; video encode
CPU ms per frame (all encoder threads, from process CPU time) for H.264 and AV1, against the frame
period of one 30 fps camera (ratio > 1: one core cannot keep up with one camera).

Part 2 (real processes): two `ar-puppeteer camera` processes publish lavfi patterns at 30 fps
through a zenoh router held by this process, which samples both at 30 Hz like the recorder
(`CameraTrack.sample` per tick) and encodes them (`EpisodeVideoWriter`). Same-run baseline: the
same ticks sampling the same streams without writing video. Reported: CPU % of the recorder side
and of the camera processes, tick lateness (what a joint frame would see), camera-to-dataset
latency (capture stamp -> frame muxed in the MP4), frame age at its tick, encoder backlog.

    python bench/camera.py [--seconds 8] [--size 320x240]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from ar_puppeteer.recorder.camera_track import CameraTrack  # noqa: E402
from ar_puppeteer.recorder.video import VideoConfig  # noqa: E402
from ar_puppeteer.transport.camera import CameraSubscriber  # noqa: E402
from ar_puppeteer.transport.jpeg import JpegDecoder, JpegEncoder  # noqa: E402
from ar_puppeteer.transport.link import open_session  # noqa: E402
from ar_puppeteer.wire.keys import Keys  # noqa: E402
from ar_puppeteer.security import pki  # noqa: E402
from conftest import router_link  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
PERIOD_MS = 1000 / 30


def proc_cpu_s(pid: int | str = "self") -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def pattern(width: int, height: int, n: int) -> list[av.VideoFrame]:
    with av.open(f"testsrc2=size={width}x{height}:rate=30", format="lavfi") as c:
        frames = []
        for f in c.decode(video=0):
            frames.append(f)
            if len(frames) >= n:
                return frames
    return frames


def per_frame_costs(width: int, height: int, n: int = 90) -> list[tuple]:
    frames = pattern(width, height, n)
    rgb = [f.to_ndarray(format="rgb24") for f in frames]
    enc, dec = JpegEncoder(width, height), JpegDecoder()

    def cpu_ms(fn, items) -> float:
        c0 = time.thread_time()
        for x in items:
            fn(x)
        return (time.thread_time() - c0) / len(items) * 1e3

    convert = cpu_ms(lambda a: av.VideoFrame.from_ndarray(a, format="rgb24").reformat(format="yuvj420p"), rgb)
    jpeg_enc = cpu_ms(enc.encode, rgb)
    jpegs = [enc.encode(a) for a in rgb]
    jpeg_dec = cpu_ms(dec.decode, jpegs)
    rows = [(f"JPEG encode {width}x{height} (ms CPU/frame)", jpeg_enc, convert, "RGB->YUV alone"),
            (f"JPEG decode {width}x{height} (ms CPU/frame)", jpeg_dec, convert, "RGB->YUV alone"),
            (f"JPEG size {width}x{height} (kB/frame)", np.mean([len(j) for j in jpegs]) / 1e3, None, "")]
    yuv = [f.reformat(format="yuv420p") for f in frames]
    for codec in ("h264", "av1"):
        cfg = VideoConfig(codec=codec, threads=0 if codec == "av1" else 1)
        path = Path(tempfile.mkdtemp(prefix="bench-camera-")) / "v.mp4"
        c0 = proc_cpu_s()
        t0 = time.perf_counter()
        with av.open(str(path), "w", format="mp4") as out:
            stream = out.add_stream(cfg.encoder, rate=30, options=cfg.options())
            stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
            for i, f in enumerate(yuv):
                f.pts = i
                for p in stream.encode(f):
                    out.mux(p)
            for p in stream.encode():
                out.mux(p)
        cpu = (proc_cpu_s() - c0) / len(yuv) * 1e3
        wall = (time.perf_counter() - t0) / len(yuv) * 1e3
        rows.append((f"{codec} encode {width}x{height} (ms CPU/frame, wall {wall:.1f})", cpu, PERIOD_MS,
                     "one camera's frame period"))
        rows.append((f"{codec} size {width}x{height} (kB/frame)", path.stat().st_size / len(yuv) / 1e3, None, ""))
    return rows


def pipeline(seconds: float, width: int, height: int, codec: str | None, tmp: Path) -> dict:
    """Two camera processes -> router -> two CameraTracks sampled at 30 Hz (codec None: no video)."""
    keys = Keys()
    link, endpoint = router_link(keys)   # the follower's TLS and access control (role camera)
    names = ("front", "wrist")
    with open_session(link) as session:
        subs = [CameraSubscriber(session, keys, n) for n in names]
        procs = [subprocess.Popen(
            [sys.executable, "-m", "ar_puppeteer", "camera", "--connect", endpoint, "--name", n,
             "--source", f"testsrc2=size={width}x{height}:rate=30", "--source-format", "lavfi"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for n in names]
        try:
            end = time.monotonic() + 30
            while any(s.latest() is None for s in subs) and time.monotonic() < end:
                time.sleep(0.05)
            if any(s.latest() is None for s in subs):
                raise RuntimeError("the camera processes did not start publishing")
            time.sleep(1.0)
            tracks = [CameraTrack(s, 30, width, height, VideoConfig(codec=codec or "h264")) for s in subs]
            if codec:
                for i, t in enumerate(tracks):
                    t.start_episode(tmp / f"ds-{codec}", 0, i)
            late, ages, backlog = [], [], []
            cam_c0 = [proc_cpu_s(p.pid) for p in procs]
            c0, t0 = proc_cpu_s(), time.monotonic()
            k = 0
            while time.monotonic() - t0 < seconds:
                deadline = t0 + k / 30
                time.sleep(max(0.0, deadline - time.monotonic()))
                late.append((time.monotonic() - deadline) * 1e3)
                wall = time.time_ns()
                for t, s in zip(tracks, subs):
                    if codec:
                        ages.append(t.sample(k, wall)[0] * 1e3)
                        backlog.append(t._writer.backlog_frames)
                    else:
                        f = s.at_or_before(wall)
                        ages.append((wall - f.stamp_ns) / 1e6)
                k += 1
            wall_s = time.monotonic() - t0
            cpu = proc_cpu_s() - c0
            cam_cpu = [proc_cpu_s(p.pid) - c for p, c in zip(procs, cam_c0)]
            t_fin = time.monotonic()
            videos = [t.finish_episode() for t in tracks] if codec else []
            drain_s = time.monotonic() - t_fin
            cpu_with_drain = proc_cpu_s() - c0
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait(10)
        for s in subs:
            s.close()
    late, ages = np.asarray(late), np.asarray(ages)
    out = {"ticks": k, "recorder_pct": 100 * cpu / wall_s,
           "recorder_pct_incl_drain": 100 * cpu_with_drain / (wall_s + drain_s),
           "camera_pct": 100 * sum(cam_cpu) / wall_s / len(procs),
           "late_p50": np.percentile(late, 50), "late_p99": np.percentile(late, 99), "late_max": late.max(),
           "age_p50": np.percentile(ages, 50), "age_p95": np.percentile(ages, 95),
           "backlog_max": max(backlog) if backlog else 0, "drain_s": drain_s}
    if videos:
        out["latency_p50"] = float(np.mean([v.latency_ms_p50 for v in videos]))
        out["latency_p95"] = float(np.max([v.latency_ms_p95 for v in videos]))
        out["encode_ms"] = float(np.mean([v.encode_ms_mean for v in videos]))
        out["substituted"] = sum(v.frames_substituted for v in videos)
    return out


def _row(metric, value, baseline, note=""):
    ratio = "" if baseline in (None, 0) or value is None else f"{value / baseline:.2f}x"
    fmt = (lambda v: "" if v is None else f"{v:.2f}")
    return metric, fmt(value), fmt(baseline), ratio, note


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--size", default="320x240")
    args = ap.parse_args()
    os.environ.setdefault("SVT_LOG", "1")
    pki.use_temporary_pki()   # the router's mutual TLS, without the user's own files
    width, height = (int(v) for v in args.size.split("x"))
    rows = [_row(m, v, b, n) for m, v, b, n in per_frame_costs(width, height)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-camera-"))
    base = pipeline(args.seconds, width, height, None, tmp)
    for codec in ("h264", "av1"):
        r = pipeline(args.seconds, width, height, codec, tmp)
        rows += [
            _row(f"{codec}: recorder-side CPU % (2 x 30 fps)", r["recorder_pct"], base["recorder_pct"],
                 "baseline: same ticks, no video"),
            _row(f"{codec}: recorder-side CPU % incl. final drain", r["recorder_pct_incl_drain"], base["recorder_pct"]),
            _row(f"{codec}: camera process CPU % (each)", r["camera_pct"], base["camera_pct"]),
            _row(f"{codec}: tick lateness p99 (ms)", r["late_p99"], base["late_p99"], "joint frames' view"),
            _row(f"{codec}: tick lateness max (ms)", r["late_max"], base["late_max"]),
            _row(f"{codec}: camera-to-dataset latency p50 (ms)", r["latency_p50"], PERIOD_MS, "vs frame period"),
            _row(f"{codec}: camera-to-dataset latency p95 (ms)", r["latency_p95"], PERIOD_MS),
            _row(f"{codec}: frame age at its tick p95 (ms)", r["age_p95"], base["age_p95"]),
            _row(f"{codec}: encoder thread ms/frame (wall)", r["encode_ms"], PERIOD_MS),
            _row(f"{codec}: max encoder backlog (frames)", r["backlog_max"], None,
                 f"drain at stop {r['drain_s']:.2f} s, substituted {r['substituted']}"),
        ]
    widths = [max(len(str(r[i])) for r in rows + [("metric", "measured", "baseline", "ratio", "")])
              for i in range(5)]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))  # noqa: E731
    print(f"\nar-puppeteer camera benchmark ({os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
          f"PyAV {av.__version__}, {width}x{height}, {args.seconds:g} s per pipeline run)\n")
    print(line(("metric", "measured", "baseline", "ratio", "")))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(line(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
