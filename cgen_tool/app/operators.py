"""Operators: the actions the CLI and the desktop app share. No pipeline logic lives elsewhere.

Each operator takes explicit arguments, returns plain results and leaves printing and
exit codes to its front end.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from cgen_tool.render import scene as render
from cgen_tool.core.atomic import ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.generate.pipeline import default_model_path
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.core.presets import load_hand_shape, load_pose

MESH_FORMATS = ("obj", "ply", "glb")
# Orbit angles (azimuth, elevation) of the two preview views of a right hand, from its
# thumb side: back of the hand, then the palm. A left hand's views are mirrored.
PREVIEW_VIEWS = ((150.0, 30.0), (150.0, -60.0))


def make_hand(side: str = "right", kind: str = "builtin", mano_dir: Path | None = None) -> HandModel:
    """The built-in hand, or the user's MANO hand when ``kind == 'mano'``."""
    if side not in ("right", "left"):
        raise CgenError(f"side must be 'right' or 'left', got '{side}'")
    if kind == "builtin":
        return HandModel.builtin(side)
    if kind == "mano":
        if mano_dir is None:
            raise CgenError("--hand mano needs --mano-dir, the folder holding MANO_RIGHT.pkl / MANO_LEFT.pkl")
        from cgen_tool.hand.mano import load_mano_asset

        return HandModel(load_mano_asset(Path(mano_dir), side))
    raise CgenError(f"unknown hand '{kind}' (known: builtin, mano)")


def pose_hand(hand: HandModel, pose: str, shape: str = "average") -> HandPose:
    """Pose ``hand`` with a pose preset or JSON pose file and a hand-shape preset."""
    pose_vector = load_pose(pose, hand)
    violation = float(hand.limit_violation(pose_vector))
    if violation > 1e-6:
        pose_vector = hand.project_to_limits(pose_vector)
    with torch.no_grad():
        return hand.skin(pose_vector, load_hand_shape(shape, hand))


def preview_images(meshes: list[render.RenderMesh], side: str = "right",
                   width: int = 640, height: int = 480) -> list[np.ndarray]:
    """The standard preview views of a set of meshes, rendered headlessly."""
    scene = render.Scene(meshes)
    views = [(az if side == "right" else 180.0 - az, el) for az, el in PREVIEW_VIEWS]
    return [scene.render(render.framing_camera(scene, az, el), width, height) for az, el in views]


def export_posed_hand(hand: HandModel, posed: HandPose, out_dir: Path, stem: str,
                      formats: tuple[str, ...] = MESH_FORMATS, preview: bool = True) -> list[Path]:
    """Write the posed hand as meshes and a two-view PNG preview; returns the written paths."""
    from exporters.mesh import write_mesh

    unknown = set(formats) - set(MESH_FORMATS)
    if unknown:
        raise CgenError(f"unknown mesh format(s) {sorted(unknown)} (known: {', '.join(MESH_FORMATS)})")
    out_dir = ensure_writable_dir(out_dir)
    vertices = posed.vertices[0].detach().cpu().numpy()
    faces = hand.faces.cpu().numpy()
    written = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        write_mesh(path, vertices, faces)
        written.append(path)
    if preview:
        mesh = render.RenderMesh(vertices, faces, base_color=render.SKIN_COLOR)
        path = out_dir / f"{stem}.png"
        render.write_png(path, render.contact_sheet(preview_images([mesh], hand.side), columns=2))
        written.append(path)
    return written


DEMO_POSES = ("flat", "relaxed", "fist", "pinch")


def run_demo(out_dir: Path, progress: Callable[[list], Iterable] | None = None) -> list[Path]:
    """The pipeline on built-in inputs: both hands in each demo pose as meshes and
    previews with one contact sheet of them all, then, with the shipped model, grasps
    generated on the bundled mug (USD stage, meshes, parameters, previews)."""
    out_dir = ensure_writable_dir(out_dir)
    written, sheet, labels = [], [], []
    jobs = [(side, pose) for side in ("right", "left") for pose in DEMO_POSES]
    hands = {side: make_hand(side) for side in ("right", "left")}
    for side, pose in (progress(jobs) if progress else jobs):
        hand = hands[side]
        posed = pose_hand(hand, pose)
        written += export_posed_hand(hand, posed, out_dir, f"hand_{side}_{pose}")
        mesh = render.RenderMesh(posed.vertices[0].numpy(), hand.faces.numpy(), base_color=render.SKIN_COLOR)
        sheet.append(preview_images([mesh], side, 320, 240)[0])
        labels.append(f"{side} {pose}")
    path = out_dir / "hands.png"
    render.write_png(path, render.contact_sheet(sheet, columns=len(DEMO_POSES), labels=labels))
    written.append(path)
    if default_model_path().exists():
        written.append(demo_generate(out_dir, hands))
    return written


DEMO_OBJECT = "pybullet/mug"   # a validation object: the shipped model never saw it


def demo_generate(out_dir: Path, hands: dict[str, HandModel], samples: int = 8) -> Path:
    """Generate grasps on the bundled demo object with the shipped model; the results folder."""
    from cgen_tool.generate.pipeline import GenerateRequest, generate_grasps, load_generator
    from cgen_tool.objects.library import build_object, library
    from cgen_tool.results.folder import write_object_results
    from cgen_tool.contact.solver import ContactSolver

    spec = next(s for s in library("val") if s.name == DEMO_OBJECT)
    obj = build_object(spec)
    request = GenerateRequest(samples=samples, side="both", seed=0, preset="balanced")
    grasps = generate_grasps(obj, load_generator(), ContactSolver(hands["right"]), request)
    return write_object_results(out_dir, "mug", obj, grasps, hands.__getitem__)
