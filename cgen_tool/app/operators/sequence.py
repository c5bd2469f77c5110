"""``sequence``: author a two-hand sequence (trim, retime, mirror, clean up) and write it, its
USD stage or its pictures."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cgen_tool.app.registry import Context, operator, param
from cgen_tool.core.presets import preset_names

if TYPE_CHECKING:
    from cgen_tool.core.sequence import TwoHandSequence
    from cgen_tool.hand.model import HandModel


SHEET_FRAMES = 8
MAX_GIF_FRAMES = 150     # a longer sequence is shown by frames spread over it, at a rate that keeps its duration
MAX_GIF_FPS = 30.0


def _naming_names() -> list[str]:
    from exporters.rig import naming_names

    return naming_names()


@dataclass(kw_only=True)
class SequenceParams:
    sequence: Path = param(help="A two-hand sequence file (.json or .npz, cgen_tool.core.sequence).", argument=True)
    frames: str | None = param(None, "Keep frames A:B (Python slice rules: 10:, :-5, 0:300).")
    fps: float | None = param(None, "Resample the sequence at this frame rate, over the same duration (joint "
                                    "rotations slerped, translations interpolated).", minimum=1.0, maximum=1000.0)
    mirror: bool = param(False, "Reflect the sequence: right hands become left ones and the other way round.",
                         is_flag=True)
    clean_up: bool = param(False, "Move the hands out of each other in every frame, keeping the contacts they "
                                  "had (near-contacts snap to touching) and the motion smooth.", is_flag=True)
    out: Path | None = param(None, "Write the edited sequence here (.json or .npz).")
    stage: Path | None = param(None, "Write the sequence as a USD stage here (.usda or .usdc): both hands rigged "
                                     "and animated over the frames.")
    sheet: Path | None = param(None, "Write a contact sheet of frames spread over the sequence here (.png); "
                                     "where the hands touch is coloured, right red and left blue.")
    gif: Path | None = param(None, "Write the sequence as an animated GIF here (.gif).")
    meshes: Path | None = param(None, "Write each hand's posed mesh in every frame into this folder "
                                      "(<name>_<side>_<frame>.<format>).", dir_only=True)
    mesh_format: str = param("obj", "Format of the --meshes files.", choices=("obj", "ply", "glb"))
    mano_dir: Path | None = param(None, "Your MANO folder, for a sequence posed for MANO hands "
                                        "(interhand-import --mano-dir).")
    export_preset: str = param("blender", lambda: f"USD target ({', '.join(preset_names('export'))}).")
    joint_names: str | None = param(None, lambda: f"Joint naming of the rigs ({', '.join(_naming_names())}).",
                                    choices=lambda: _naming_names())


def frame_range(text: str) -> tuple[int | None, int | None]:
    from cgen_tool.core.errors import CgenError

    start, colon, stop = text.partition(":")
    try:
        if not colon:
            raise ValueError
        return (int(start) if start.strip() else None), (int(stop) if stop.strip() else None)
    except ValueError:
        raise CgenError(f"--frames {text!r}: write A:B, A: or :B with whole numbers") from None


@operator("sequence", SequenceParams)
def sequence(params: SequenceParams, ctx: Context) -> list[Path]:
    """Edit a two-hand sequence (keep a frame range, retime it, mirror it) and write the result as a
    sequence file and/or a USD stage with both hands rigged and animated."""
    from cgen_tool.core.errors import CgenError
    from cgen_tool.app.operators.hand import sequence_hands
    from cgen_tool.core.sequence import mirrored, read_sequence, retimed, trimmed, write_sequence

    if all(getattr(params, name) is None for name in ("out", "stage", "sheet", "gif", "meshes")):
        raise CgenError("nothing to write: give --out (a sequence file), --stage (a USD stage), --sheet, --gif "
                        "or --meshes")
    for option, path, suffix in (("--sheet", params.sheet, ".png"), ("--gif", params.gif, ".gif")):
        if path is not None and path.suffix.lower() != suffix:
            raise CgenError(f"{path}: {option} writes a {suffix} file")
    clip = read_sequence(params.sequence)
    if params.frames is not None:
        clip = trimmed(clip, *frame_range(params.frames))
    if params.fps is not None:
        clip = retimed(clip, params.fps)
    if params.mirror:
        clip = mirrored(clip)
    hand_for = sequence_hands({t.hand for t in clip.tracks.values()}, params.mano_dir, str(params.sequence))
    if params.clean_up:
        from cgen_tool.contact.sequence_cleanup import CleanUpSettings, clean_up_sequence

        settings = CleanUpSettings()
        bar = ctx.progress(total=settings.steps, desc="clean-up", unit="step")
        done = 0

        def advance(steps: int) -> None:
            nonlocal done
            ctx.cancel.raise_if_cancelled()
            bar.update(steps - done)
            done = steps

        try:
            clip, report = clean_up_sequence(clip, hand_for, settings, progress=advance)
        finally:
            bar.close()
        ctx.log(report.summary())
    written = []
    if params.out is not None:
        written.append(write_sequence(params.out, clip))
    if params.stage is not None:
        written.append(write_sequence_stage(params.stage, clip, hand_for, params.export_preset, params.joint_names,
                                            {"sequence": Path(params.sequence).name}))
    meshes = [] if params.meshes is None else write_frame_meshes(params.meshes, Path(params.sequence).stem, clip,
                                                                  hand_for, params.mesh_format)
    if params.sheet is not None or params.gif is not None:
        from cgen_tool.render.scene import contact_sheet, write_gif, write_png
        from cgen_tool.render.sequence_preview import sequence_images, spread_frames

        if params.sheet is not None:
            shown = spread_frames(SHEET_FRAMES, clip.frames)
            images = sequence_images(clip, hand_for, shown)
            write_png(params.sheet, contact_sheet(images, columns=4, labels=[f"frame {f}" for f in shown]))
            written.append(params.sheet)
        if params.gif is not None:
            shown = spread_frames(MAX_GIF_FRAMES, clip.frames)
            write_gif(params.gif, sequence_images(clip, hand_for, shown),
                      fps=min(MAX_GIF_FPS, clip.fps * len(shown) / clip.frames))
            written.append(params.gif)
    for path in written:
        ctx.log(f"wrote {path} ({clip.frames} frames at {clip.fps:g} fps; hands: {', '.join(clip.tracks)})")
    if meshes:
        ctx.log(f"wrote {len(meshes)} hand meshes to {params.meshes}")
    return written + meshes


def write_sequence_stage(path: Path, clip: TwoHandSequence, hand_for: Callable[[str], HandModel], preset: str,
                         naming: str | None, provenance: dict) -> Path:
    """The sequence's USD stage, each hand mesh's ``contact`` primvar where it touches the other."""
    from cgen_tool.measure.touch import sequence_contacts
    from exporters.usd import export_sequence_stage

    return export_sequence_stage(path, clip, hand_for, preset, naming=naming, provenance=provenance,
                                 contacts=sequence_contacts(clip, hand_for))


def write_frame_meshes(folder: Path, name: str, clip: TwoHandSequence, hand_for: Callable[[str], HandModel],
                       mesh_format: str) -> list[Path]:
    """Each present hand's mesh in every frame, as ``folder/<name>_<side>_<frame>.<format>``."""
    import numpy as np

    from cgen_tool.measure.touch import posed_tracks
    from exporters.mesh import write_mesh

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for side, vertices in posed_tracks(clip, hand_for).items():
        faces = hand_for(side).faces.numpy()
        for frame in np.flatnonzero(clip.tracks[side].present):
            path = folder / f"{name}_{side}_{frame:04d}.{mesh_format}"
            write_mesh(path, vertices[frame], faces)
            written.append(path)
    return written
