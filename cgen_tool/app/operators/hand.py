"""``hand``: pose the hand from a preset or pose file; write meshes and a preview."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cgen_tool.app.registry import Context, operator, param
from cgen_tool.core.errors import CgenError
from cgen_tool.core.presets import preset_names

if TYPE_CHECKING:
    from collections.abc import Callable

    import numpy as np

    from cgen_tool.hand.model import HandModel, HandPose
    from cgen_tool.render.scene import RenderMesh

MESH_FORMATS = ("obj", "ply", "glb")
# Orbit angles (azimuth, elevation) of the two preview views of a right hand, from its
# thumb side: back of the hand, then the palm. A left hand's views are mirrored.
PREVIEW_VIEWS = ((150.0, 30.0), (150.0, -60.0))


def make_hand(side: str = "right", kind: str = "builtin", mano_dir: Path | None = None) -> HandModel:
    """The built-in hand, or the user's MANO hand when ``kind == 'mano'``."""
    from cgen_tool.hand.model import HandModel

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


def sequence_hands(kinds: set[str], mano_dir: Path | None, where: str) -> Callable[[str], HandModel]:
    """``hand_for(side)`` for a sequence whose tracks are posed for the hands named in ``kinds``
    (``builtin`` or ``mano``, the tracks' ``hand``); each model made once, when first asked for."""
    if len(kinds) != 1:
        raise CgenError(f"{where}: its hands are posed for different models ({', '.join(sorted(kinds))})")
    kind = kinds.pop()
    if kind == "mano" and mano_dir is None:
        raise CgenError(f"{where}: its hands are posed for MANO; pass --mano-dir, the folder holding "
                        "MANO_RIGHT.pkl / MANO_LEFT.pkl")
    made: dict[str, HandModel] = {}

    def hand_for(side: str) -> HandModel:
        if side not in made:
            made[side] = make_hand(side, kind, mano_dir)
        return made[side]

    return hand_for


def pose_hand(hand: HandModel, pose: str, shape: str = "average") -> HandPose:
    """Pose ``hand`` with a pose preset or JSON pose file and a hand-shape preset."""
    import torch

    from cgen_tool.hand.presets import load_hand_shape, load_pose

    pose_vector = load_pose(pose, hand)
    violation = float(hand.limit_violation(pose_vector))
    if violation > 1e-6:
        pose_vector = hand.project_to_limits(pose_vector)
    with torch.no_grad():
        return hand.skin(pose_vector, load_hand_shape(shape, hand))


def preview_images(meshes: list[RenderMesh], side: str = "right", width: int = 640, height: int = 480
                   ) -> list[np.ndarray]:
    """The standard preview views of a set of meshes, rendered headlessly."""
    from cgen_tool.render import scene as render

    scene = render.Scene(meshes)
    views = [(az if side == "right" else 180.0 - az, el) for az, el in PREVIEW_VIEWS]
    return [scene.render(render.framing_camera(scene, az, el), width, height) for az, el in views]


def export_posed_hand(hand: HandModel, posed: HandPose, out_dir: Path, stem: str,
                      formats: tuple[str, ...] = MESH_FORMATS, preview: bool = True) -> list[Path]:
    """Write the posed hand as meshes and a two-view PNG preview; returns the written paths."""
    import numpy as np
    from exporters.mesh import write_mesh

    from cgen_tool.core.atomic import ensure_writable_dir
    from cgen_tool.render import scene as render

    unknown = set(formats) - set(MESH_FORMATS)
    if unknown:
        raise CgenError(f"unknown mesh format(s) {sorted(unknown)} (known: {', '.join(MESH_FORMATS)})")
    vertices = posed.vertices[0].detach().cpu().numpy()
    faces = hand.faces.cpu().numpy()
    if not np.isfinite(vertices).all() or len(faces) == 0:
        raise CgenError(f"{stem}: the posed hand has NaN or infinite vertices, or no faces; nothing written")
    out_dir = ensure_writable_dir(out_dir)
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


@dataclass
class HandParams:
    pose: str = param("relaxed", lambda: f"Pose preset ({', '.join(preset_names('poses'))}) or a JSON pose file.")
    side: str = param("right", "Which hand.", choices=("right", "left"))
    shape: str = param("average", lambda: f"Hand-shape preset ({', '.join(preset_names('hands'))}).")
    hand: str = param("builtin", "The built-in MakeHuman-derived hand, or your own MANO model.",
                      choices=("builtin", "mano"))
    mano_dir: Path | None = param(None, "Folder with MANO_RIGHT.pkl / MANO_LEFT.pkl.")
    format: str = param("obj,ply,glb", "Comma-separated mesh formats to write.")
    preview: bool = param(True, "Also render a PNG preview.")
    out: Path = param(Path("out/hand"), "Output folder.")


@operator("hand", HandParams)
def hand(params: HandParams, ctx: Context) -> list[Path]:
    """Pose the hand from a preset or pose file and write meshes and a preview."""
    model = make_hand(params.side, params.hand, params.mano_dir)
    posed = pose_hand(model, params.pose, params.shape)
    stem = f"hand_{params.side}_{Path(params.pose).stem}"
    formats = tuple(f.strip().lower() for f in params.format.split(",") if f.strip())
    written = export_posed_hand(model, posed, params.out, stem, formats, params.preview)
    for path in written:
        ctx.log(f"wrote {path}")
    return written
