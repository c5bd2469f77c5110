"""The desktop app's real window under Xvfb, driven through its callbacks (tests/tools/app_smoke.py),
and the app's refusal to start without a display."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_S = 300   # the smoke run takes about 50 s on 2 cores; Mesa's CPU Vulkan has hung before


def _cli(*args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cgen_tool.app.cli", *args], capture_output=True, text=True,
                          env=env, timeout=120, cwd=ROOT)


@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed (make test installs it)")
def test_the_window_opens_generates_selects_keeps_and_exports(tmp_path):
    from cgen_tool.app.desktop.screen import virtual_screen

    with virtual_screen() as framebuffer:
        try:
            run = subprocess.run([sys.executable, str(ROOT / "tests/tools/app_smoke.py"), str(tmp_path),
                                  str(framebuffer)], capture_output=True, text=True, timeout=WATCHDOG_S, cwd=ROOT)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the app's window did not finish within {WATCHDOG_S} s (a hung Vulkan driver?); "
                        "the watchdog stopped it")
    lines = [line for line in run.stdout.splitlines() if line.startswith("REPORT ")]
    assert run.returncode == 0 and lines, run.stderr[-3000:]
    report = json.loads(lines[0][len("REPORT "):])
    assert report["first_frame"] and report["drawn"]
    assert report["generated"] == 4
    assert report["ticks"] > 50                    # the window kept ticking while the worker generated
    assert report["selected"] == 2 and report["marks"] == ["", "", "keep", ""]
    assert report["list_index"] == 2 and report["list_items"].startswith("[keep] 02 R")
    assert report["message"] == "4 samples on mug"
    assert report["samples_widget"] == 4 and report["preset_widget"] == "fast"   # the panel shows the settings
    folder = tmp_path / "export" / "mug"
    assert report["export_message"].startswith(f"wrote 1 grasps to {folder}")
    assert {"stage.usda", "grasps.json", "hand_000.obj", "preview.png"} <= set(report["written"])
    assert len(json.loads((folder / "grasps.json").read_text())["grasps"]) == 1
    # Coarse pixels of the real screen: the heat-mapped object and the skin are in the view.
    view = np.asarray(Image.open(tmp_path / "viewport.png").convert("RGB")).astype(int)
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    skin = (abs(r - 219) < 40) & (abs(g - 168) < 40) & (abs(b - 140) < 45) & (r > g) & (g > b)
    dark_heat = (b > r) & (b > g + 10) & (r + g + b < 200)         # low contact: the colour map's dark purple
    assert skin.mean() > 0.002, skin.mean()
    assert dark_heat.mean() > 0.02, dark_heat.mean()
    window = np.asarray(Image.open(tmp_path / "app.png").convert("RGB"))
    assert window.shape[0] > 600 and window.shape[1] > 1000


def test_without_a_display_the_app_says_so_in_one_line():
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    run = _cli("app", env=env)
    assert run.returncode == 1
    assert run.stderr.count("\n") == 1 and run.stderr.startswith("error: the app cannot open a window: no display")
    assert "cgen-tool generate" in run.stderr and "Traceback" not in run.stderr


def test_with_a_display_that_does_not_answer_the_app_says_so():
    env = {**os.environ, "DISPLAY": ":187"}
    run = _cli("app", env=env)
    assert run.returncode == 1
    assert "the X display :187 does not answer" in run.stderr and run.stderr.count("\n") == 1
