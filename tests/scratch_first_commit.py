import os, subprocess, sys, time, json
from test_recorder_support import control, wait_recorder
from ar_puppeteer.transport.link import LinkConfig, open_session
from test_video import COLOUR_SOURCE

def test_first_commit(tmp_path, follower_proc, recorders):
    f = follower_proc()
    cams = []
    for name in ("front", "wrist"):
        cams.append(subprocess.Popen([sys.executable, "-m", "ar_puppeteer", "camera", "--connect", f.endpoint,
                    "--name", name, "--source", "testsrc2=size=320x240:rate=30", "--source-format", "lavfi"],
                    stdout=open(tmp_path / f"{name}.log", "wb"), stderr=subprocess.STDOUT))
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(int(os.environ.get("HOGS", "0")))]
    try:
        root = tmp_path / "ds"
        rp = recorders(root, f.endpoint, "--camera", "front", "--camera", "wrist", "--log-level", "debug")
        with open_session(LinkConfig(mode="client", connect=(f.endpoint,))) as s:
            wait_recorder(s, f.keys, lambda st: st["follower_present"], 15)
            for ep in range(3):
                control(s, f.keys, "start", "t")
                wait_recorder(s, f.keys, lambda st: st["frames"] >= 60, 20)
                control(s, f.keys, "stop")
                t0 = time.monotonic()
                wait_recorder(s, f.keys, lambda st: st["total_episodes"] == ep + 1, 120)
                print("episode", ep, "committed after", round(time.monotonic() - t0, 3), "s", os.getloadavg())
        print(rp.log()[-3000:])
    finally:
        for p in cams + hogs:
            p.kill()
