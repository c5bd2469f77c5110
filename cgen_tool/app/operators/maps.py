"""``maps``: the contact maps of a grasp dataset, for training."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cgen_tool.app.registry import Context, operator, param, seed_param


@dataclass(kw_only=True)
class MapsParams:
    dataset: Path = param(help="A dataset folder of synth or grab-import.", argument=True)
    out: Path = param(help="The maps cache to write (.npz), for cgen-tool train --data.")
    val_fraction: float = param(0.1, "Share of the objects held out for the validation loss.",
                                minimum=0.0, maximum=0.5)
    seed: int = seed_param("Seed of the object split.")
    mano: Path | None = param(None, "Folder with MANO_RIGHT.pkl, for datasets from grab-import.", dir_only=True)
    hold_labels: Path | None = param(None, "Hold labels of this dataset (scripts/label_holds.py): keep only the "
                                     "grasps that held in all six drops; objects without labels are left out.",
                                     dir_only=True)


@operator("maps", MapsParams)
def maps(params: MapsParams, ctx: Context) -> Any:
    """Compute the contact maps of a grasp dataset (cgen-tool synth or grab-import) for training."""
    from cgen_tool.core.atomic import ensure_writable_dir
    from cgen_tool.core.errors import CgenError
    from cgen_tool.learn.maps_build import build_maps_cache

    if not Path(params.dataset).is_dir():
        raise CgenError(f"{params.dataset}: dataset folder not found")
    ensure_writable_dir(Path(params.out).parent)
    keep = None
    if params.hold_labels is not None:
        from cgen_tool.synth.hold_labels import held_every_way, read_labels

        labels = read_labels(params.hold_labels)
        if not labels:
            raise CgenError(f"{params.hold_labels}: no hold-label shards (part-*.npz) here; "
                            "run scripts/label_holds.py first")
        keep = held_every_way(labels)
    cache = build_maps_cache(params.dataset, params.out, params.val_fraction, params.seed, mano_dir=params.mano,
                             progress=True, keep=keep, log=ctx.log)
    n_val = int((cache.split == "val").sum())
    ctx.log(f"{len(cache.split)} grasps on {int(cache.object_id.max()) + 1} objects "
            f"({n_val} of them on held-out objects) -> {params.out}")
    return cache
