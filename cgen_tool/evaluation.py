"""Measure grasps with the literature's yardsticks, per object and overall.

A results folder holds one subfolder per object with ``grasps.json`` (parameters, see
:mod:`exporters.params`) and the object mesh ``object.obj`` in metres, as written by
``cgen-tool generate`` and ``cgen-tool batch``. Scenes are Y-up, so gravity is -y.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Callable, Iterable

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


def evaluate_objects(items: Iterable[tuple[str, ObjectMesh, list[Grasp]]], simulate: bool = True
                     ) -> dict[str, dict[str, float]]:
    """``(name, object, grasps)`` triples -> :func:`metrics.summarise`'s per-object and overall
    figures, with the diversity of all grasps pooled in ``overall`` (``entropy_pooled``,
    ``cluster_size_pooled``: the papers' figures, measured over a whole test set)."""
    hands: dict[str, HandModel] = {}

    def hand_for(side: str) -> HandModel:
        if side not in hands:
            hands[side] = HandModel.builtin(side)
        return hands[side]

    per_object, pooled = {}, []
    for name, obj, grasps in items:
        if not grasps:
            continue
        result = evaluate_grasps(obj, grasps, hand_for, simulate)
        pooled.append(result.pop("keypoints"))
        per_object[name] = result
    if not per_object:
        raise CgenError("no grasps to evaluate")
    summary = metrics.summarise(per_object)
    entropy, size = metrics.diversity(np.concatenate(pooled))
    summary["overall"]["entropy_pooled"], summary["overall"]["cluster_size_pooled"] = entropy, size
    return summary


def evaluate_folder(results_dir: Path, simulate: bool = True, progress=None) -> dict[str, dict[str, float]]:
    """Evaluate every object subfolder of a results folder (see :func:`evaluate_objects`)."""
    from exporters.params import read_params

    from .assets import load_object

    results_dir = Path(results_dir)
    folders = sorted(p for p in results_dir.iterdir() if (p / GRASPS_FILE).exists()) if results_dir.is_dir() else []
    if not folders:
        raise CgenError(f"{results_dir}: no object folders with {GRASPS_FILE} to evaluate")
    items = ((folder.name, load_object(folder / OBJECT_FILE, units="m").mesh, read_params(folder / GRASPS_FILE))
             for folder in (progress(folders) if progress else folders))
    return evaluate_objects(items, simulate)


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


# Literature figures (ContactGen on GRAB, DESIGN.md) beside which our figures are printed.
PAPER = {"penetration_volume": 2.72, "contact": 0.96, "simulation_displacement": 2.16,
         "entropy_pooled": 2.88, "cluster_size_pooled": 4.11}


def markdown_table(summary: dict[str, dict[str, float]], reference: dict[str, dict[str, float]] | None = None,
                   reference_name: str = "reference") -> list[str]:
    """The overall figures as a Markdown table beside the paper's (and, optionally, a
    second summary's), then one row per object."""
    o = summary["overall"]
    rows = [("penetration volume (cm³, mean)", "penetration_volume"), ("contact ratio", "contact"),
            ("contact ratio within 2 mm", "contact_2mm"),
            ("simulation displacement 0.15 s (cm, mean)", "simulation_displacement"),
            ("simulation displacement 1 s (cm, mean)", "simulation_displacement_1s"),
            ("entropy, all grasps pooled (max ln 20 = 3.00)", "entropy_pooled"),
            ("cluster size, all grasps pooled (cm)", "cluster_size_pooled")]
    head = "| metric | value |" + (f" {reference_name} |" if reference else "") + " ContactGen paper |"
    lines = [head, "|---|---:|" + ("---:|" if reference else "") + "---:|"]
    for label, key in rows:
        if key not in o:
            continue
        cells = [f"{o[key]:.2f}"]
        if reference:
            cells.append(f"{reference['overall'].get(key, float('nan')):.2f}")
        cells.append(f"{PAPER[key]:.2f}" if key in PAPER else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    short = {"penetration_volume": "pen. cm³", "contact": "contact", "contact_2mm": "contact 2 mm",
             "simulation_displacement": "sim. cm", "simulation_displacement_1s": "sim. 1 s cm",
             "entropy": "entropy", "cluster_size": "cluster cm"}
    keys = [k for _, k in rows[:5] if k in o] + ["entropy", "cluster_size"]
    lines += ["", "| object | " + " | ".join(short[k] for k in keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, row in summary.items():
        if name != "overall":
            lines.append(f"| {name} | " + " | ".join(f"{row.get(k, float('nan')):.2f}" for k in keys) + " |")
    return lines
