"""``interhand-import``: an InterHand2.6M capture's 3D joints as a two-hand sequence (no MANO needed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import Context, operator, param


@dataclass(kw_only=True)
class InterhandParams:
    annot_dir: Path = param(help="InterHand2.6M's annotations folder (holding train/, val/, test/).", argument=True)
    split: str = param("val", "Which split's files to read.", choices=("train", "val", "test"))
    capture: str = param(help="The capture id.")
    frames: str | None = param(None, "Frame indices A:B (A <= index < B; A: or :B for open ends).")
    camera: str | None = param(None, "Express the hands in this camera's frame instead of the world's.")
    out: Path = param(help="The sequence file to write (.json or .npz).")
    stage: Path | None = param(None, "Also write the sequence as a USD stage (.usda or .usdc).")
    export_preset: str = param("blender", "USD target of --stage.")


@operator("interhand-import", InterhandParams)
def interhand_import(params: InterhandParams, ctx: Context) -> list[Path]:
    """Import one InterHand2.6M capture from its joint_3d.json: the built-in hand is fitted to
    each hand's 21 joints (the subject's shape from its bone lengths, then every frame, inside
    the joint limits), giving a two-hand sequence file and optionally its USD stage."""
    from cgen_tool.app.operators.sequence import frame_range
    from cgen_tool.core.sequence import write_sequence
    from cgen_tool.hand.model import HandModel, hands_by_side
    from cgen_tool.synth.interhand import import_interhand

    frames = frame_range(params.frames) if params.frames is not None else (None, None)
    hand_for = hands_by_side(HandModel.builtin("right"))
    clip = import_interhand(params.annot_dir, params.split, params.capture, hand_for, frames, params.camera,
                            log=ctx.log)
    written = [write_sequence(params.out, clip)]
    if params.stage is not None:
        from cgen_tool.app.operators.sequence import write_sequence_stage

        written.append(write_sequence_stage(params.stage, clip, hand_for, params.export_preset, None,
                                            {"source": clip.source}))
    for path in written:
        ctx.log(f"wrote {path} ({clip.frames} frames, hands: {', '.join(clip.tracks)})")
    return written
