"""Benchmark: which cheap measure predicts the six-direction hold test?

    python bench/hold_predictor.py [--objects 26] [--skip 8] [--per-object 12] [--workers 2] \
        [--grasps checkpoints/model_eval/KEY] [--cache checkpoints/model_eval/measured]

The six-direction hold test (:func:`cgen_tool.measure.physics.hold_test`: 1 s of gravity along
each of ±x, ±y, ±z, each hand part a static triangle mesh) costs some 10 s a grasp, too much to
rank the candidates inside ``generate``. On grasps the shipped model generated for validation
objects (a model report's stored grasps, ``--grasps``: by default the newest; the first object
of each family, then the second, ...), after the first ``--skip`` of each object (those a
stand-in was chosen on), this compares with the test's verdicts:

- ``six drops``: the object dropped afresh for 35 steps along each of the six directions into
  the hand as one static body, the mean displacement (what the selection's second stage ranked
  by before the stand-in), alone and with the selection's charges and bonus
  (:func:`cgen_tool.generation.selection.weighed_hold`: penetration, no opposition, contact
  wrench quality);
- ``stand-in``: the hold test with each part its convex hull (``hold_test(..., stand_in=True)``),
  the capped mean over the six (:func:`~cgen_tool.generation.selection.hull_hold_cm`), alone and
  with the charges and bonus at several weights on down (the shipped one is
  :data:`~cgen_tool.generation.selection.DOWN_WEIGHT`).

The verdicts are read from the model report's measurement cache (``--cache``) where it holds
the object for this code, else the test is run here. For each measure it prints the area under
the ROC curve (AUC; 0.5 is chance) for telling the grasps held in all six directions, and those
held along down, from the others: the mean over objects (the selection ranks within an object)
and pooled; then the CPU seconds a grasp of each simulation.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import time
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

ROOT = Path(__file__).resolve().parents[1]
DOWN_WEIGHTS = (0.0, 1.0, 2.0, 3.0)


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    positive = positive.astype(bool)
    if positive.all() or not positive.any():
        return float("nan")
    ranks = rankdata(scores)
    n_pos, n_neg = positive.sum(), (~positive).sum()
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def newest_grasps() -> Path:
    """The most recently written folder of a model report's generated grasps."""
    folders = [p for p in (ROOT / "checkpoints" / "model_eval").iterdir() if p.is_dir() and p.name != "measured"]
    return max(folders, key=lambda p: p.stat().st_mtime)


def measure_object(name: str, grasps_dir: str, cache: str, skip: int, per_object: int) -> list[dict[str, float]]:
    """Per grasp of ``name`` (after the first ``skip``, up to ``per_object``): the test's verdicts,
    the six drops, the stand-in, the selection's terms, and the seconds each simulation took."""
    import torch

    from cgen_tool.evaluation import report as evaluation
    from cgen_tool.generation import selection
    from cgen_tool.hand.model import HandModel
    from cgen_tool.measure import physics
    from cgen_tool.objects.library import build_object, library
    from cgen_tool.synth.store import file_name, read_grasp_arrays

    torch.set_num_threads(1)
    obj = build_object(next(s for s in library("val") if s.name == name))
    grasps = read_grasp_arrays(Path(grasps_dir) / file_name(name))[0]
    stored = Path(cache) / f"{evaluation._result_key(evaluation._measuring_digest(), obj, grasps, True, True)}.npz"
    verdicts = dict(np.load(stored)) if stored.exists() else None
    hand = HandModel.builtin("right")
    hand_for = {"right": hand}.get
    faces, labels = hand.faces.numpy(), hand.part_labels.numpy()
    gravities = list(physics.HOLD_GRAVITIES.values())   # -y first
    rows = []
    with physics.DropTest(obj.vertices, obj.faces) as drop:
        for k in range(skip, min(skip + per_object, len(grasps))):
            posed = hand.skin_grasp(grasps[k])
            verts = posed.vertices[0].numpy().astype(np.float64)
            row: dict[str, float] = {}
            if verdicts is None:
                test = physics.hold_test(drop, verts, faces, labels)
                row["six"], row["down"] = float(test.directions_held == 6), float(test.held_down)
            else:
                row["six"], row["down"] = float(verdicts["held_all_six"][k]), float(verdicts["held_down"][k])
            start = time.process_time()
            row["six drops cm"] = float(np.mean([run[0] for run in drop.displacements(verts, faces, gravities)]))
            row["t six drops"] = time.process_time() - start
            start = time.process_time()
            stand_in = physics.hold_test(drop, verts, faces, labels, stand_in=True)
            row["t stand-in"] = time.process_time() - start
            for weight in DOWN_WEIGHTS:
                row[f"stand-in {weight:g}"] = selection.hull_hold_cm(stand_in, weight)
            selection.contact_scores(obj, [grasps[k]], [posed], hand_for, processes=1)
            row["terms cm"] = float(selection.weighed_hold([grasps[k]], drop_cm=[0.0])[0])
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=26, help="validation objects, one of each family in turn")
    parser.add_argument("--skip", type=int, default=8, help="grasps of each object left out first")
    parser.add_argument("--per-object", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--grasps", type=Path, default=None, help="a model report's grasps [the newest]")
    parser.add_argument("--cache", type=Path, default=ROOT / "checkpoints" / "model_eval" / "measured")
    args = parser.parse_args()

    from cgen_tool.objects.library import library

    families: dict[str, list[str]] = {}
    for spec in library("val"):
        families.setdefault(spec.name.split("/")[0], []).append(spec.name)
    order = [names[i] for i in range(max(map(len, families.values()))) for names in families.values() if i < len(names)]
    names = order[:args.objects]
    grasps = args.grasps or newest_grasps()
    with cf.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(measure_object, n, str(grasps), str(args.cache), args.skip, args.per_object)
                   for n in names]
        objects = {}
        for name, future in zip(names, futures):
            objects[name] = future.result()
            print(f"{name}: {len(objects[name])} grasps", flush=True)

    measures = {"six drops": lambda r: r["six drops cm"], "six drops + terms": lambda r: r["six drops cm"] + r["terms cm"]}
    measures["stand-in"] = lambda r: r["stand-in 0"]
    for weight in DOWN_WEIGHTS:
        measures[f"stand-in, down x{weight:g} + terms"] = lambda r, w=weight: r[f"stand-in {w:g}"] + r["terms cm"]
    every = [r for rows in objects.values() for r in rows]
    print(f"\n{len(every)} grasps of {grasps.name} on {len(objects)} objects: held in all six "
          f"{np.mean([r['six'] for r in every]):.0%}, along down {np.mean([r['down'] for r in every]):.0%}")
    print(f"{'measure (cm, lower holds better)':<34} {'AUC all six: objects':>21} {'pooled':>7} "
          f"{'AUC down: objects':>18} {'pooled':>7}")
    for label, measure in measures.items():
        cells = []
        for verdict in ("six", "down"):
            within = [auc(-np.array([measure(r) for r in rows]), np.array([r[verdict] for r in rows]))
                      for rows in objects.values()]
            pooled = auc(-np.array([measure(r) for r in every]), np.array([r[verdict] for r in every]))
            within = [a for a in within if not np.isnan(a)]   # objects with grasps both held and not
            mean = float(np.mean(within)) if within else float("nan")
            cells.append(f"{mean:>{21 if verdict == 'six' else 18}.3f} {pooled:>7.3f}")
        print(f"{label:<34} " + " ".join(cells))
    print(f"CPU a grasp: six drops {np.mean([r['t six drops'] for r in every]):.2f} s, "
          f"stand-in {np.mean([r['t stand-in'] for r in every]):.2f} s")


if __name__ == "__main__":
    main()
