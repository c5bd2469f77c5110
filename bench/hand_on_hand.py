"""Benchmark: hand-on-hand generation, the other hand generated on a posed one.

    python bench/hand_on_hand.py [--samples 20] [--poses relaxed,flat,fist] [--sheet docs/images/hand_on_hand.png]
                                 [--model model/contactgen_cpu.pt]

For each given right hand (a pose preset), runs ``cgen-tool hand-on-hand --side left`` and
measures every generated pair on the full meshes: the shared volume (cm³) and deepest vertex
(mm) of the two hands, and whether they touch (within 2 mm). Prints per pose and overall,
the time per pose against one ``generate`` of the same number of samples on the bundled mug
(the reference, measured in the same run), and writes a contact sheet of the first pairs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from cgen_tool.core.types import Grasp  # noqa: E402
from cgen_tool.hand.model import HandModel, hands_by_side  # noqa: E402
from cgen_tool.measure.metrics import hand_hand_penetration  # noqa: E402
from cgen_tool.measure.touch import touch_weights  # noqa: E402
from cgen_tool.render import scene as render  # noqa: E402
from cgen_tool.render.sequence_preview import CONTACT_COLORS  # noqa: E402


def cli(*args: str) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cgen_tool.app.cli", *args], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def pairs(folder: Path, hand_for) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(given vertices, given faces, generated vertices, generated faces) per sample."""
    import trimesh

    given = trimesh.load(folder / "object.obj", process=False, force="mesh")
    out = []
    for record in json.loads((folder / "grasps.json").read_text())["grasps"]:
        grasp = Grasp(side=record["side"], pose=np.array(record["pose"]), shape=np.array(record["shape"]),
                      trans=np.array(record["trans"]), hand=record.get("hand", "builtin"))
        hand = hand_for(grasp.side)
        with torch.no_grad():
            vertices = hand.skin_grasp(grasp).vertices[0].double().numpy()
        out.append((np.asarray(given.vertices), np.asarray(given.faces), vertices, hand.faces.numpy()))
    return out


def picture(given_v, given_f, v, f) -> np.ndarray:
    colours = {}
    for key, (a, b, other) in {"right": (given_v, given_f, (v, f)), "left": (v, f, (given_v, given_f))}.items():
        shade = np.tile(render.HAND_COLORS[key], (len(a), 1))
        shade[touch_weights(a, *other) > 0] = CONTACT_COLORS[key]
        colours[key] = shade
    meshes = [render.RenderMesh(given_v, given_f, colors=colours["right"]), render.RenderMesh(v, f, colors=colours["left"])]
    scene = render.Scene(meshes)
    return scene.render(render.framing_camera(scene, 30.0, 35.0), 320, 240)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--poses", default="relaxed,flat,fist")
    parser.add_argument("--sheet", type=Path, default=None)
    parser.add_argument("--model", type=Path, default=None, help="a model file [default: hand-on-hand's own]")
    args = parser.parse_args()
    hand_for = hands_by_side(HandModel.builtin("right"))
    work = Path(tempfile.mkdtemp(prefix="hand_on_hand_"))
    from cgen_tool.objects.library import build_object, library
    from exporters.mesh import write_mesh

    mug = build_object(next(s for s in library("val") if s.name == "pybullet/mug"))
    write_mesh(work / "mug.obj", mug.vertices, mug.faces)
    reference = cli("generate", str(work / "mug.obj"), "--units", "m", "--out", str(work / "mug"), "-n",
                    str(args.samples), "--no-previews")
    print(f"reference: generate on the bundled mug, {args.samples} samples: {reference:.1f} s")
    volumes, depths, touching, images, labels = [], [], [], [], []
    for pose in args.poses.split(","):
        model = ["--model", str(args.model)] if args.model else []
        seconds = cli("hand-on-hand", "--side", "left", "--pose", pose, "-n", str(args.samples), "--out",
                      str(work / "hoh"), "--no-previews", *model)
        measured = [(hand_hand_penetration(*p), p) for p in pairs(work / "hoh" / f"right_hand_{pose}", hand_for)]
        v = np.array([m.volume_cm3 for m, _ in measured])
        d = np.array([m.depth_mm for m, _ in measured])
        t = np.array([m.touching() for m, _ in measured])
        volumes.append(v), depths.append(d), touching.append(t)
        print(f"{pose:>8}: {len(v)} pairs in {seconds:.1f} s ({seconds / reference:.2f} of the reference); "
              f"shared volume mean {v.mean():.2f} cm3 (max {v.max():.2f}), deepest mean {d.mean():.1f} mm, "
              f"touching {t.mean():.0%}")
        for k, (_, p) in enumerate(measured[:4]):
            images.append(picture(*p))
            labels.append(f"{pose} hand, sample {k}")
    v, d, t = (np.concatenate(x) for x in (volumes, depths, touching))
    print(f"overall: {len(v)} pairs; shared volume mean {v.mean():.2f} cm3, median {np.median(v):.2f}; "
          f"deepest mean {d.mean():.1f} mm; touching {t.mean():.0%}")
    if args.sheet is not None:
        render.write_png(args.sheet, render.contact_sheet(images, columns=4, labels=labels))
        print(f"wrote {args.sheet}")


if __name__ == "__main__":
    main()
