"""``demo``: the pipeline on built-in inputs (the hand in its presets, grasps on the mug)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cgen_tool.app.operators.hand import export_posed_hand, make_hand, pose_hand, preview_images
from cgen_tool.app.registry import Context, operator, param

if TYPE_CHECKING:
    from cgen_tool.hand.model import HandModel

DEMO_POSES = ("flat", "relaxed", "fist", "pinch")
DEMO_OBJECT = "pybullet/mug"   # a validation object: the shipped model never saw it


@dataclass
class DemoParams:
    out: Path = param(Path("out/demo"), "Output folder.")


def demo_generate(out_dir: Path, hands: dict[str, HandModel], samples: int = 8) -> Path:
    """Generate grasps on the bundled demo object with the shipped model; the results folder."""
    from cgen_tool.generation.pipeline import GenerateRequest, Generator
    from cgen_tool.objects.library import build_object, library
    from cgen_tool.results.folder import write_object_results

    spec = next(s for s in library("val") if s.name == DEMO_OBJECT)
    obj = build_object(spec)
    request = GenerateRequest(samples=samples, side="either", seed=0, preset="balanced")
    generate = Generator.load(hand_for=hands.__getitem__)
    return write_object_results(out_dir, "mug", obj, generate(obj, request), generate.hand_for)


@operator("demo", DemoParams)
def demo(params: DemoParams, ctx: Context) -> list[Path]:
    """Run the pipeline on built-in inputs and write meshes and previews."""
    from cgen_tool.core.atomic import ensure_writable_dir
    from cgen_tool.generation.pipeline import default_model_path
    from cgen_tool.render import scene as render

    out_dir = ensure_writable_dir(params.out)
    written, sheet, labels = [], [], []
    jobs = [(side, pose) for side in ("right", "left") for pose in DEMO_POSES]
    hands = {side: make_hand(side) for side in ("right", "left")}
    bar = ctx.progress(total=len(jobs), desc="demo", unit="hand")
    try:
        for side, pose in jobs:
            ctx.cancel.raise_if_cancelled()
            hand = hands[side]
            posed = pose_hand(hand, pose)
            written += export_posed_hand(hand, posed, out_dir, f"hand_{side}_{pose}")
            mesh = render.RenderMesh(posed.vertices[0].numpy(), hand.faces.numpy(), base_color=render.SKIN_COLOR)
            sheet.append(preview_images([mesh], side, 320, 240)[0])
            labels.append(f"{side} {pose}")
            bar.update(1)
    finally:
        bar.close()
    path = out_dir / "hands.png"
    render.write_png(path, render.contact_sheet(sheet, columns=len(DEMO_POSES), labels=labels))
    written.append(path)
    if default_model_path().exists():
        written.append(demo_generate(out_dir, hands))
    ctx.log(f"wrote {len(written)} files under {out_dir} (overview: {out_dir / 'hands.png'})")
    return written
