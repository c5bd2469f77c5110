"""``interhand-import`` (an InterHand2.6M capture, with or without MANO) and ``arctic-import``
(an ARCTIC sequence, with MANO): two-hand sequences from datasets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cgen_tool.app.registry import Context, operator, param

if TYPE_CHECKING:
    from cgen_tool.core.sequence import TwoHandSequence
    from cgen_tool.hand.model import HandModel


@dataclass(kw_only=True)
class ImportOutputs:
    """What a dataset import writes besides the sequence file."""

    out: Path = param(help="The sequence file to write (.json or .npz).")
    stage: Path | None = param(None, "Also write the sequence as a USD stage (.usda or .usdc).")
    export_preset: str = param("blender", "USD target of --stage.")
    as_dataset: Path | None = param(None, "Also write the frames where the hands touch as a grasp dataset here, "
                                          "each hand the object of the other (for maps and train: a hand-on-hand "
                                          "model of your own).", dir_only=True)
    dataset_every: int = param(5, "Take every this many touching frames into --as-dataset.", minimum=1)

    def write(self, clip: TwoHandSequence, hand_for: Callable[[str], HandModel], name: str,
              ctx: Context) -> list[Path]:
        from cgen_tool.app.operators.sequence import write_sequence_stage
        from cgen_tool.core.sequence import write_sequence

        written = [write_sequence(self.out, clip)]
        if self.stage is not None:
            written.append(write_sequence_stage(self.stage, clip, hand_for, self.export_preset, None,
                                                {"source": clip.source}))
        for path in written:
            ctx.log(f"wrote {path} ({clip.frames} frames, hands: {', '.join(clip.tracks)})")
        if self.as_dataset is not None:
            from cgen_tool.synth.interaction_data import write_interaction_dataset

            data = write_interaction_dataset(clip, hand_for, self.as_dataset, name, self.dataset_every)
            ctx.log(f"wrote {len(data.files)} objects to {data.folder} (every {self.dataset_every}th of "
                    f"{data.frames_touching} frames where the hands touch, each hand the other's object)")
            written += data.files
        return written


@dataclass(kw_only=True)
class InterhandParams(ImportOutputs):
    annot_dir: Path = param(help="InterHand2.6M's annotations folder (holding train/, val/, test/).", argument=True)
    split: str = param("val", "Which split's files to read.", choices=("train", "val", "test"))
    capture: str = param(help="The capture id.")
    frames: str | None = param(None, "Frame indices A:B (A <= index < B; A: or :B for open ends).")
    camera: str | None = param(None, "Express the hands in this camera's frame instead of the world's.")
    mano_dir: Path | None = param(None, "Your MANO folder (MANO_RIGHT.pkl / MANO_LEFT.pkl): apply the capture's "
                                        "MANO_NeuralAnnot fits exactly with MANO instead of fitting the built-in "
                                        "hand to the joints.")


@operator("interhand-import", InterhandParams)
def interhand_import(params: InterhandParams, ctx: Context) -> list[Path]:
    """Import one InterHand2.6M capture as a two-hand sequence file, and optionally its USD stage.
    Without MANO, the built-in hand is fitted to each hand's 21 joints of joint_3d.json (the
    subject's shape from its bone lengths, then every frame, inside the joint limits); with
    --mano-dir, the MANO_NeuralAnnot fits are applied with your MANO as the dataset made them."""
    from cgen_tool.app.operators.hand import sequence_hands
    from cgen_tool.app.operators.sequence import frame_range
    from cgen_tool.synth.interhand import import_interhand, import_interhand_mano

    frames = frame_range(params.frames) if params.frames is not None else (None, None)
    if params.mano_dir is None:
        hand_for = sequence_hands({"builtin"}, None, str(params.annot_dir))
        clip = import_interhand(params.annot_dir, params.split, params.capture, hand_for, frames, params.camera,
                                log=ctx.log)
    else:
        hand_for = sequence_hands({"mano"}, params.mano_dir, str(params.annot_dir))
        clip = import_interhand_mano(params.annot_dir, params.split, params.capture, hand_for, params.mano_dir,
                                     frames, params.camera, log=ctx.log)
    return params.write(clip, hand_for, f"interhand_{params.split}_{params.capture}", ctx)


@dataclass(kw_only=True)
class ArcticParams(ImportOutputs):
    mano_file: Path = param(help="An ARCTIC sequence's MANO fits: raw_seqs/sNN/<sequence>.mano.npy.", argument=True)
    mano_dir: Path = param(help="Your MANO folder (MANO_RIGHT.pkl / MANO_LEFT.pkl).")
    fps: float = param(30.0, "The sequence's frame rate.", minimum=1.0, maximum=1000.0)
    frames: str | None = param(None, "Keep frames A:B (Python slice rules).")


@operator("arctic-import", ArcticParams)
def arctic_import(params: ArcticParams, ctx: Context) -> list[Path]:
    """Import an ARCTIC sequence's two hands from its .mano.npy, applied exactly with your MANO
    (finger values as offsets from hands_mean, world frame, metres), as a two-hand sequence file
    and optionally its USD stage."""
    from cgen_tool.app.operators.hand import sequence_hands
    from cgen_tool.app.operators.sequence import frame_range
    from cgen_tool.core.sequence import trimmed
    from cgen_tool.synth.arctic import import_arctic

    hand_for = sequence_hands({"mano"}, params.mano_dir, str(params.mano_file))
    clip = import_arctic(params.mano_file, hand_for, params.mano_dir, params.fps, log=ctx.log)
    if params.frames is not None:
        clip = trimmed(clip, *frame_range(params.frames))
    return params.write(clip, hand_for, f"arctic_{params.mano_file.name.split('.')[0]}", ctx)
