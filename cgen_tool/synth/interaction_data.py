"""A two-hand sequence as a grasp dataset, each hand the object of the other (``--as-dataset``).

Hand-on-hand generation learns from hands touching hands. Every frame in which the two hands
touch (within 2 mm) gives two object files in the synthesis dataset's layout
(:mod:`cgen_tool.synth.store`): the left hand's posed mesh as the object and the right hand
as its grasp, and the scene mirrored, so that the right hand is the object and the
mirrored left hand the grasp (datasets hold right hands). Each scene is centred on its
object. The objects' meshes are written beside them (``meshes/``), so ``maps`` and ``train``
read the folder as they read a synthesised one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cgen_tool.core.atomic import ensure_writable_dir
from cgen_tool.core.sequence import TwoHandSequence, mirrored, trimmed
from cgen_tool.core.types import ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.measure.metrics import CONTACT_TOLERANCE_M, signed_distances
from cgen_tool.measure.touch import posed_tracks
from cgen_tool.synth.store import file_name, write_object

MESHES = "meshes"
REFLECT_Z = np.array([1.0, 1.0, -1.0])   # core.sequence.mirrored's reflection


@dataclass
class InteractionDataset:
    folder: Path
    frames_touching: int = 0
    files: list[Path] = field(default_factory=list)


def write_interaction_dataset(clip: TwoHandSequence, hand_for: Callable[[str], HandModel], out_dir: Path,
                              name: str, every: int = 1, seed: int = 0) -> InteractionDataset:
    """Every ``every``-th touching frame of ``clip`` as two object files in ``out_dir`` (see the
    module's docstring), named ``<name>_fNNNN_<object side>_hand``."""
    from exporters.mesh import write_mesh

    out = InteractionDataset(ensure_writable_dir(out_dir))
    ensure_writable_dir(out.folder / MESHES)
    if not {"right", "left"} <= set(clip.tracks):
        return out
    posed = posed_tracks(clip, hand_for)
    together = np.flatnonzero(clip.tracks["right"].present & clip.tracks["left"].present)
    touching = [f for f in together
                if signed_distances(posed["right"][f], posed["left"][f], hand_for("left").faces.numpy()).min()
                <= CONTACT_TOLERANCE_M]
    out.frames_touching = len(touching)
    for frame in touching[::max(1, every)]:
        scene = trimmed(clip, int(frame), int(frame) + 1)
        for object_side, view in (("left", scene), ("right", mirrored(scene))):
            grasp = view.tracks["right"]
            hand = hand_for("left")
            # the object is the left hand, or the right one reflected (mirrored: z -> -z), as posed already
            vertices = posed["left"][frame] if object_side == "left" else posed["right"][frame] * REFLECT_Z
            centre = 0.5 * (vertices.min(0) + vertices.max(0))
            object_name = f"{name}_f{int(frame):04d}_{object_side}_hand"
            mesh_path = out.folder / MESHES / f"{Path(file_name(object_name)).stem}.obj"
            write_mesh(mesh_path, vertices - centre, hand.faces.numpy())
            mesh = ObjectMesh(object_name, vertices - centre, hand.faces.numpy(), source=str(mesh_path))
            params = np.concatenate([grasp.pose[0], grasp.shape[0], grasp.trans[0] - centre])[None]
            spec = {"name": object_name, "kind": "file", "path": str(mesh_path.resolve()), "units": "m",
                    "source": f"{clip.source} frame {int(frame)}"}
            scores = np.full((1, len(_score_names())), np.nan)
            out.files.append(write_object(out.folder, spec, mesh, seed, params, [f"{clip.source}#{int(frame)}"],
                                          scores, hand=grasp.hand))
    return out


def _score_names() -> tuple[str, ...]:
    from cgen_tool.synth.synthesiser import SCORE_NAMES

    return SCORE_NAMES
