"""``grab-import``: GRAB's right-hand grasps as a training set (needs the user's MANO)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cgen_tool.app.registry import Context, operator, param, seed_param


@dataclass(kw_only=True)
class GrabImportParams:
    grab_dir: Path = param(help="The folder holding GRAB's grab/ and tools/.", argument=True)
    mano: Path = param(help="Folder holding your MANO_RIGHT.pkl (GRAB's hands are MANO).")
    out: Path = param(help="Folder for one <object>.npz per object (the synthesis dataset's format).",
                      dir_only=True)
    stride: int = param(10, "Keep one frame in N (GRAB runs at 120 fps).", minimum=1)
    max_per_sequence: int = param(20, "At most N grasps per sequence, spread evenly (0: no limit).", minimum=0)
    min_contact: int = param(20, "Object vertices the right hand must touch for a frame to count as a grasp.",
                             minimum=1)
    seed: int = seed_param("Seed of the object surface samples.")
    progress: bool = param(True, "Show a progress bar.")


@operator("grab-import", GrabImportParams)
def grab_import(params: GrabImportParams, ctx: Context) -> Any:
    """Import GRAB's right-hand grasps (GRAB_DIR: the folder holding grab/ and tools/) as
    training objects in the object's own frame, with MANO parameters; build the maps
    cache from OUT with the same MANO model."""
    from cgen_tool.synth.grab import ImportSettings, import_grab

    settings = ImportSettings(stride=params.stride, max_per_sequence=params.max_per_sequence or None,
                              min_contact=params.min_contact, seed=params.seed)

    def bar(sequences):
        watch = ctx.progress(total=len(sequences), desc="grab-import", unit="sequence")
        try:
            for sequence in sequences:
                ctx.cancel.raise_if_cancelled()
                yield sequence
                watch.update(1)
        finally:
            watch.close()

    summary = import_grab(params.grab_dir, params.mano, params.out, settings,
                          progress=bar if params.progress else None)
    ctx.log(f"{summary.grasps} grasps on {len(summary.objects)} objects from {summary.sequences} sequences "
            f"({len(summary.skipped_sequences)} without right-hand contact) in {params.out}")
    return summary
