"""The README's pictures of the desktop app, taken from the app itself under Xvfb.

Opens the bundled mug, generates 8 samples (right and left hands alternating), and saves the
window after generating (Generate panel and Samples list), with the contact heat map, with a
left-hand sample in its part colours behind the half-transparent object, and with a two-hand
sequence (the best right and left samples closing on the mug together) in the Sequence panel,
and left hands generated on that sequence's right hand (Generate the other hand). The 3D view is ray cast, so these pictures
are the same on every machine. Usage: python scripts/app_screenshots.py [OUT_DIR]
(default docs/images); needs Xvfb.
"""

import sys
import tempfile
import time
from pathlib import Path


def two_hand_clip(model, path: Path) -> Path:
    """A two-hand sequence of the best right and the best left sample closing on the object
    together (24 frames), written with the sequence format's own writer."""
    import numpy as np

    from cgen_tool.core.sequence import HandTrack, TwoHandSequence, write_sequence

    obj = model.object.vertices
    centre = 0.5 * (obj.min(0) + obj.max(0))
    tracks = {}
    for side in ("right", "left"):
        grasp = model.samples[next(k for k in model.order("hold") if model.samples[k].grasp.side == side)].grasp
        away = grasp.trans - centre
        away[1] = 0.0
        steps = np.linspace(1.0, 0.0, 24)[:, None]
        tracks[side] = HandTrack(pose=np.tile(grasp.pose, (24, 1)), shape=np.tile(grasp.shape, (24, 1)),
                                 trans=grasp.trans + steps * 0.08 * away / np.linalg.norm(away),
                                 present=np.ones(24, bool))
    return write_sequence(path, TwoHandSequence(fps=24.0, tracks=tracks, source="app_screenshots"))


def main(out: Path) -> None:
    from PIL import Image

    from cgen_tool.app.desktop.screen import read_screen, virtual_screen

    out.mkdir(parents=True, exist_ok=True)
    with virtual_screen() as framebuffer:
        import open3d.visualization.gui as gui

        from cgen_tool.app.desktop.model import AppModel
        from cgen_tool.app.desktop.window import AppWindow, wait_for_frame

        root = Path(tempfile.mkdtemp(prefix="cgen-shots-"))
        app = gui.Application.instance
        app.initialize()
        model = AppModel(config=root / "config", work_dir=root / "work")
        window = AppWindow(model, 1400, 860)

        def shot(name: str) -> None:
            model.revision += 1
            wait_for_frame(window)
            frame = window.window.os_frame
            image = Image.fromarray(read_screen(framebuffer, (frame.x, frame.y, frame.width, frame.height)))
            image.quantize(256, dither=Image.Dither.NONE).save(out / name, optimize=True)   # a quarter the size
            print(f"wrote {out / name}")

        window._open_demo()
        model.settings.samples, model.settings.side = 8, "either"
        window.samples_edit.int_value, window.side.selected_index = 8, 2
        model.generate()
        while model.busy:
            app.run_one_tick()
            time.sleep(0.01)
        window.sort.selected_index = 1          # sorted by the drop test: the best holding first
        best = model.order("hold")[0]
        model.select(best)
        model.mark("keep")
        window.frame_object()
        shot("app_samples.png")
        window._set_view("heat_map", True)
        shot("app_heat_map.png")
        window._set_view("heat_map", False)
        left = [k for k in model.order("hold") if model.samples[k].grasp.side == "left"][1]
        model.select(left)
        window._set_view("part_colours", True)
        window._set_view("object_opacity", 0.45)
        window.opacity.double_value = 0.45
        window.frame_object()
        window.camera.azimuth_deg += 150.0
        shot("app_left_hand_parts.png")
        window._set_view("part_colours", False)
        window._set_view("object_opacity", 1.0)
        window.opacity.double_value = 1.0
        model.open_sequence(two_hand_clip(model, root / "both_hands.json"))
        model.set_frame(model.sequence.frames - 1)
        window.camera = type(window.camera)()
        window.frame_object()
        window.camera.distance *= 1.6
        shot("app_two_hands.png")
        model.settings.samples, model.settings.side = 4, "left"
        model.generate_other_hand()             # left hands on the sequence's right hand, at that frame
        while model.busy:
            app.run_one_tick()
            time.sleep(0.01)
        model.select(model.order("hold")[0])
        window.camera = type(window.camera)()
        window.frame_object()
        shot("app_hand_on_hand.png")
        window.window.close()
        app.run_one_tick()
        model.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/images"))
