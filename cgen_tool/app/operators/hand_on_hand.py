"""``hand-on-hand``: given one posed hand, generate the other hand interacting with it.

The given hand (a frame of a two-hand sequence, or a pose preset or pose file) is the
object: the CVAE predicts contact on its skin and the solver fits the other hand to it, kept
out of it both ways (the object term: the new hand's vertices against the given hand's
surface; the penetration term: points of the given hand's skin against the new hand's part
SDFs). The results folder is an object's, the given hand's posed mesh as ``object.obj``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cgen_tool.app.operators.generate import GenerateResult, GenerationParams
from cgen_tool.app.registry import Context, operator, param
from cgen_tool.core.presets import preset_names

if TYPE_CHECKING:
    from cgen_tool.core.types import ObjectMesh
    from cgen_tool.generation.pipeline import GenerateRequest

OTHER = {"right": "left", "left": "right"}
# Skin on skin: each hand gives a little, so the new hand may press half as deep into the given
# one as into an object (3 mm). On the relaxed hand, 10 samples: 3 mm gave a shared volume of
# 0.59 cm3 on average, 1 mm 0.25 cm3, 0 mm 0.15 cm3 (bench/hand_on_hand.py measures the same).
SKIN_DEPTH_M = 0.001
# The shipped model fine-tuned on hand-hand interactions (model/MODEL.md).
HAND_ON_HAND_MODEL = "contactgen_hoh.pt"


@dataclass(kw_only=True)
class HandOnHandParams(GenerationParams):
    sequence: Path | None = param(None, "Take the given hand from this two-hand sequence (.json or .npz), at "
                                        "--frame: the hand of the other side than --side.")
    frame: int = param(0, "The sequence's frame.", minimum=0)
    pose: str = param("relaxed", lambda: "Without --sequence, pose the given hand with this pose preset "
                                         f"({', '.join(preset_names('poses'))}) or pose file.")
    out: Path = param(Path("out/hand_on_hand"), "Output folder; results go to OUT/<given hand>/.")
    model: Path | None = param(None, f"A trained model file [default: the shipped hand-on-hand model, "
                                     f"model/{HAND_ON_HAND_MODEL}].")

    def request(self) -> GenerateRequest:
        return dataclasses.replace(super().request(), object_depth_m=SKIN_DEPTH_M)

    def validate(self) -> None:
        from cgen_tool.core.errors import CgenError

        if self.side not in OTHER:
            raise CgenError("--side names the hand to generate, right or left (the given hand is the other one)")
        super().validate()


def given_hand(params: HandOnHandParams) -> ObjectMesh:
    """The given hand's posed mesh, as an object named after where it came from."""
    import torch

    from cgen_tool.app.operators.hand import pose_hand
    from cgen_tool.core.errors import CgenError
    from cgen_tool.core.types import ObjectMesh
    from cgen_tool.hand.model import HandModel

    side = OTHER[params.side]
    hand = HandModel.builtin(side)
    if params.sequence is None:
        vertices = pose_hand(hand, params.pose).vertices[0]
        name = f"{side}_hand_{Path(params.pose).stem}"
    else:
        from cgen_tool.core.sequence import read_sequence

        clip = read_sequence(params.sequence)
        track = clip.tracks.get(side)
        if params.frame >= clip.frames:
            raise CgenError(f"{params.sequence}: --frame {params.frame} is past its last frame ({clip.frames - 1})")
        if track is None or not track.present[params.frame]:
            raise CgenError(f"{params.sequence}: no {side} hand in frame {params.frame} to generate the {params.side} "
                            "hand on")
        if track.hand != hand.asset.name:
            raise CgenError(f"{params.sequence}: its {side} hand is posed for {track.hand}; hand-on-hand takes the "
                            f"built-in hand")
        t = lambda a: torch.as_tensor(a[params.frame], dtype=hand.dtype)[None]  # noqa: E731
        with torch.no_grad():
            vertices = hand.skin(t(track.pose), t(track.shape), t(track.trans)).vertices[0]
        name = f"{Path(params.sequence).stem}_frame{params.frame:04d}_{side}_hand"
    return ObjectMesh(name=name, vertices=vertices.double().numpy(), faces=hand.faces.numpy(),
                      source=str(params.sequence or params.pose))


@operator("hand-on-hand", HandOnHandParams)
def hand_on_hand(params: HandOnHandParams, ctx: Context) -> GenerateResult:
    """Generate the --side hand interacting with the other one, given posed (a frame of a
    two-hand sequence, or a pose preset or file): a USD stage, meshes, parameters and previews
    under OUT/<given hand>/, the given hand as the object."""
    from cgen_tool.app.operators.generate import check_generation, generate_into
    from cgen_tool.core.paths import model_dir

    if params.model is None:
        params = dataclasses.replace(params, model=model_dir() / HAND_ON_HAND_MODEL)
    check_generation(params, params.out, ctx)
    mesh = given_hand(params)
    return generate_into(params.out, mesh.name, mesh, "", params, ctx, what=mesh.source)
