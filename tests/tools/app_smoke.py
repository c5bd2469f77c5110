"""The desktop app's smoke run under Xvfb (tests/test_app_window.py runs it under a watchdog).

Opens the demo mug, generates 4 samples, selects one, keeps it and exports, through the
window's own callbacks and the model; prints a JSON report and saves a screenshot.
Usage: DISPLAY=:N python tests/tools/app_smoke.py OUT_DIR FRAMEBUFFER (Xvfb's -fbdir file;
the caller runs Xvfb, which must outlive this process: Open3D holds its X connection to the end).
"""

import json
import sys
import time
from pathlib import Path


def main(out: Path, framebuffer: Path) -> None:
    from cgen_tool.app.desktop.screen import read_screen

    import open3d.visualization.gui as gui

    from cgen_tool.app.desktop.model import AppModel
    from cgen_tool.app.desktop.window import AppWindow, wait_for_frame
    from cgen_tool.render.scene import write_png

    app = gui.Application.instance
    app.initialize()
    model = AppModel(config=out / "config", work_dir=out / "work")
    window = AppWindow(model)
    report = {"first_frame": wait_for_frame(window)}
    window._open_demo()                                  # the Asset panel's "Open bundled"
    model.settings.samples, model.settings.preset, model.settings.candidates = 4, "fast", 1.0
    window.generate_button.enabled and model.generate()  # the Generate button's action
    ticks = []
    while model.busy:
        start = time.monotonic()
        app.run_one_tick()
        ticks.append(time.monotonic() - start)
        time.sleep(0.005)
    report["generated"] = len(model.samples)
    report["ticks"] = len(ticks)
    window.sample_list.selected_index = 2
    window._on_pick_sample("", False)                    # a click on the third row
    model.mark("keep")                                   # the Keep button
    window.heat.checked = True
    window._set_view("heat_map", True)
    report["drawn"] = wait_for_frame(window)
    report["selected"] = model.selected
    report["marks"] = [s.mark for s in model.samples]
    report["list_items"] = window.sample_list.selected_value
    report["list_index"] = window.sample_list.selected_index
    report["message"] = window.message.text
    report["samples_widget"] = window.samples_edit.int_value
    report["preset_widget"] = window.preset.selected_text
    frame, view = window.window.os_frame, window.view.frame
    screen = read_screen(framebuffer, (frame.x, frame.y, frame.width, frame.height))
    write_png(out / "app.png", screen)
    write_png(out / "viewport.png", screen[view.y:view.y + view.height, view.x:view.x + view.width])
    window.out_edit.text_value = str(out / "export")
    model.settings.out = str(out / "export")
    model.export()                                       # the Export button's action
    while model.busy:
        app.run_one_tick()
        time.sleep(0.01)
    report["export_message"] = model.message
    report["written"] = [p.name for p in model.written]
    window.window.close()
    app.run_one_tick()
    model.close()
    print("REPORT " + json.dumps(report))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
