"""Does the desktop app's window keep ticking while a 20-sample generation runs, and does
Cancel stop it in time? Under Xvfb: the median and longest UI tick (target: median <= 50 ms,
none over 1 s) with the generation in the worker process, against the ticks of the same
window idle (the reference, measured in the same run); then the time Cancel takes (target
<= 2 s). Usage: python bench/app_responsiveness.py
"""

import time
from pathlib import Path
import tempfile

import numpy as np


def ticks_for(app, seconds: float, busy=None) -> list[float]:
    durations, end = [], time.monotonic() + seconds
    while time.monotonic() < end and (busy is None or busy()):
        start = time.monotonic()
        app.run_one_tick()
        durations.append(time.monotonic() - start)
        time.sleep(0.005)
    return durations


def main() -> None:
    from cgen_tool.app.desktop.screen import virtual_screen

    with virtual_screen():
        import open3d.visualization.gui as gui

        from cgen_tool.app.desktop.model import AppModel
        from cgen_tool.app.desktop.window import AppWindow, wait_for_frame

        root = Path(tempfile.mkdtemp(prefix="cgen-bench-app-"))
        app = gui.Application.instance
        app.initialize()
        model = AppModel(config=root / "config", work_dir=root / "work")
        window = AppWindow(model)
        window._open_demo()
        wait_for_frame(window)
        idle = ticks_for(app, 5.0)
        model.settings.samples = 20
        started = time.monotonic()
        model.generate()
        busy = ticks_for(app, 900.0, busy=lambda: model.busy)
        generation_s = time.monotonic() - started
        print(f"idle window:   {len(idle)} ticks, median {1000 * np.median(idle):.1f} ms, "
              f"max {1000 * max(idle):.1f} ms")
        print(f"generating:    {len(busy)} ticks over {generation_s:.1f} s ({len(model.samples)} samples), median "
              f"{1000 * np.median(busy):.1f} ms, max {1000 * max(busy):.1f} ms")
        slowest = int(np.argmax(busy))
        print(f"slowest tick: number {slowest + 1} of {len(busy)}"
              f"{' (the one that took in the results and drew them)' if slowest == len(busy) - 1 else ''}")
        print(f"ratio (median tick generating / idle): {np.median(busy) / np.median(idle):.2f}")
        cancels = []
        for _ in range(3):
            model.generate()
            ticks_for(app, 5.0)
            start = time.monotonic()
            model.cancel()
            while model.busy:
                app.run_one_tick()
            cancels.append(time.monotonic() - start)
        print(f"cancel after 5 s of generating: {', '.join(f'{c:.2f} s' for c in cancels)}")
        ok = np.median(busy) <= 0.050 and max(busy) <= 1.0 and max(cancels) <= 2.0
        print("targets (median <= 50 ms, max <= 1 s, cancel <= 2 s):", "met" if ok else "NOT met")
        window.window.close()
        app.run_one_tick()
        model.close()


if __name__ == "__main__":
    main()
