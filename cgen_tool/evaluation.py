"""Measure grasps with the literature's yardsticks, per object and overall.

A results folder holds one subfolder per object with ``grasps.json`` (parameters, see
:mod:`exporters.params`) and the object mesh ``object.obj`` in metres, as written by
``cgen-tool generate`` and ``cgen-tool batch``. Scenes are Y-up, so gravity is -y.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import metrics
from .errors import CgenError
from .grasp import Grasp, ObjectMesh
from .hand_asset import MIRROR
from .hand_model import HandModel

GRAVITY = (0.0, -9.8, 0.0)
OBJECT_FILE = "object.obj"
GRASPS_FILE = "grasps.json"


def posed_hand(grasp: Grasp, hand: HandModel):
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=hand.dtype)[None]

    with torch.no_grad():
        return hand.skin(t(grasp.pose), t(grasp.shape), t(grasp.trans))


def evaluate_grasps(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                    simulate: bool = True) -> dict[str, object]:
    """Per-grasp penetration (cm³), contact (strict and 2 mm), simulation displacement (cm,
    0.15 s and 1 s) and the object's diversity (entropy, cluster size in cm)."""
    out: dict[str, list[float]] = {k: [] for k in ("penetration_volume", "contact", "contact_2mm")}
    if simulate:
        out["simulation_displacement"], out["simulation_displacement_1s"] = [], []
    keypoints = []
    with metrics.DropTest(obj.vertices, obj.faces) if simulate else contextlib.nullcontext() as drop:
        for grasp in grasps:
            hand = hand_for(grasp.side)
            posed = posed_hand(grasp, hand)
            verts, faces = posed.vertices[0].numpy().astype(np.float64), hand.faces.numpy()
            try:
                out["penetration_volume"].append(metrics.penetration_volume(verts, faces, obj.vertices, obj.faces))
            except ValueError as exc:
                raise CgenError(f"{obj.source or obj.name}: {exc}")
            gap = metrics.contact_distance(verts, obj.vertices, obj.faces)
            out["contact"].append(float(gap <= 0.0))
            out["contact_2mm"].append(float(gap <= 0.002))
            if simulate:
                short, long = drop.displacement(verts, faces, (35, 240), GRAVITY)
                out["simulation_displacement"].append(short)
                out["simulation_displacement_1s"].append(long)
            kp = posed.keypoints[0].numpy()
            keypoints.append(kp @ MIRROR if grasp.side == "left" else kp)  # diversity compares right hands
    result: dict[str, object] = dict(out)
    result["keypoints"] = np.stack(keypoints)
    entropy, size = metrics.diversity(result["keypoints"])
    result["entropy"], result["cluster_size"] = entropy, size
    return result


def evaluate_folder(results_dir: Path, simulate: bool = True, progress=None) -> dict[str, dict[str, float]]:
    """Evaluate every object subfolder; returns :func:`metrics.summarise`'s per-object and
    overall figures, with the diversity of all grasps pooled in ``overall``."""
    from exporters.params import read_params

    from .assets import load_object

    results_dir = Path(results_dir)
    folders = sorted(p for p in results_dir.iterdir() if (p / GRASPS_FILE).exists()) if results_dir.is_dir() else []
    if not folders:
        raise CgenError(f"{results_dir}: no object folders with {GRASPS_FILE} to evaluate")
    hands: dict[str, HandModel] = {}

    def hand_for(side: str) -> HandModel:
        if side not in hands:
            hands[side] = HandModel.builtin(side)
        return hands[side]

    per_object, pooled = {}, []
    for folder in (progress(folders) if progress else folders):
        obj = load_object(folder / OBJECT_FILE, units="m").mesh
        result = evaluate_grasps(obj, read_params(folder / GRASPS_FILE), hand_for, simulate)
        pooled.append(result.pop("keypoints"))
        per_object[folder.name] = result
    summary = metrics.summarise(per_object)
    entropy, size = metrics.diversity(np.concatenate(pooled))
    summary["overall"]["entropy_pooled"], summary["overall"]["cluster_size_pooled"] = entropy, size
    return summary


def format_table(summary: dict[str, dict[str, float]]) -> str:
    """A fixed-width table, one row per object and the overall row last."""
    columns = [("penetration_volume", "pen cm³"), ("contact", "contact"), ("contact_2mm", "c@2mm"),
               ("simulation_displacement", "sim cm"), ("simulation_displacement_1s", "sim1s cm"),
               ("entropy", "entropy"), ("cluster_size", "clus cm")]
    columns = [(k, label) for k, label in columns if any(k in row for row in summary.values())]
    width = max(12, *(len(name) for name in summary))
    lines = [f"{'object':<{width}} " + " ".join(f"{label:>9}" for _, label in columns)]
    for name, row in summary.items():
        cells = " ".join(f"{row.get(k, float('nan')):>9.3f}" for k, _ in columns)
        lines.append(f"{name:<{width}} {cells}")
    return "\n".join(lines)
