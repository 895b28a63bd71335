"""The desktop's live plots (inputs/viser_plots.py) on a real viser server: tracking error in
mrad (radian-sized values made every uPlot tick read "0"), labelled axes with units, and the
lag plot split by stage."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import viser
from ar_puppeteer.inputs.viser_plots import STAGE_KEYS, STAGES, LivePlots
from conftest import free_port

NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))


@pytest.fixture
def gui():
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        yield server.gui
    finally:
        server.stop()


def status(seq: int, div, stages: dict | None):
    return SimpleNamespace(seq=seq, divergence_rad=div, command_rate_hz=50.0, streaming=True,
                           stage_lag_ms=stages)


def test_error_in_mrad_axes_labelled_and_lag_by_stage(gui):
    t = [0.0]
    plots = LivePlots(gui, NAMES, send_hz=1000.0, clock=lambda: t[0])
    stages = {"input": 4.0, "virtual_arm": 35.0, "follower": 30.0, "state_link": 0.3}
    for k in range(5):
        t[0] = 0.1 * k
        plots.sample(status(k, (0.004, -0.002, 0, 0, 0, 0, 0.0005), stages))
    err = plots.error.data
    assert err[1][-1] == pytest.approx(4.0) and err[2][-1] == pytest.approx(2.0)   # |.|, mrad
    assert err[7][-1] == pytest.approx(0.5)
    for chart, unit in ((plots.error, "(mrad)"), (plots.rate, "(Hz)"), (plots.timing, "(ms)")):
        x_axis, y_axis = chart.axes
        assert x_axis["label"] == "time (s, 0 = now)" and unit in y_axis["label"], chart.axes
    assert [s["label"] for s in plots.timing.series[1:]] == [f"{n} ms" for n, _ in STAGES]
    assert len(STAGE_KEYS) == len(STAGES)
    timing = plots.timing.data
    assert [col[-1] for col in timing[1:]] == [4.0, 35.0, 30.0, 0.3]
    plots.sample(status(9, None, None))   # nothing defined: gaps, not zeros
    t[0] = 1.0
    plots.sample(status(10, None, {"input": None}))
    assert all(math.isnan(col[-1]) for col in plots.timing.data[1:])
