"""Benchmark: which cheap measure predicts the six-direction hold test?

    python bench/hold_predictor.py [--objects 12] [--per-object 10] [--workers 2] \
        [--grasps checkpoints/model_eval/f267926effd7d2f3]

The six-direction hold test (:func:`cgen_tool.measure.physics.hold_test`: 1 s of gravity
along each of ±x, ±y, ±z) costs seconds a grasp, too much to rank the candidates inside
``generate``. This measures, on grasps the shipped model generated for validation objects
(the model report's stored grasps, one object of each family first), the test itself and
the candidates for a stand-in, with the time each takes:

- ``drop -y 35``: the drop-test displacement along -y alone (cm; lower is better);
- ``six N``: the object dropped afresh along each of the six directions for N steps
  (:meth:`~cgen_tool.measure.physics.DropTest.displacements`), the displacements added;
- ``wrench mu``: :func:`cgen_tool.measure.metrics.wrench_quality` (the Ferrari-Canny epsilon
  of the contact wrenches) for friction coefficients 0.5, 1 and 3 (higher is better);
- ``digits``: how many of the five digits touch the object;
- ``opposition``: the thumb opposes a finger (:func:`cgen_tool.measure.metrics.grasp_type`);
- ``drop + wrench 1``: the drop test's and the wrench quality's ranks added.

For each it prints the area under the ROC curve for telling "held in all six directions"
and "held in at least three" grasps from the others (0.5: no better than chance), and
Spearman's rank correlation with the number of directions held.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import time
from pathlib import Path

import numpy as np
from scipy.stats import rankdata, spearmanr

ROOT = Path(__file__).resolve().parents[1]
GRASPS = ROOT / "checkpoints" / "model_eval" / "f267926effd7d2f3"


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    positive = positive.astype(bool)
    if positive.all() or not positive.any():
        return float("nan")
    ranks = rankdata(scores)
    n_pos, n_neg = positive.sum(), (~positive).sum()
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def measure_object(name: str, per_object: int, grasps_dir: str) -> list[dict[str, float]]:
    import torch

    from cgen_tool.hand.model import HandModel
    from cgen_tool.measure import metrics, physics
    from cgen_tool.objects.library import build_object, library
    from cgen_tool.synth.store import file_name

    torch.set_num_threads(1)
    spec = next(s for s in library("val") if s.name == name)
    obj = build_object(spec)
    data = np.load(Path(grasps_dir) / file_name(name))
    hand = HandModel.builtin("right")
    centre = obj.vertices.mean(0)
    reach = float(np.linalg.norm(obj.vertices - centre, axis=1).max())
    rows = []
    with physics.DropTest(obj.vertices, obj.faces) as drop:
        for k in range(min(per_object, len(data["pose"]))):
            t = lambda a: torch.as_tensor(a, dtype=hand.dtype)[None]  # noqa: E731
            posed = hand.skin(t(data["pose"][k]), t(data["shape"][k]), t(data["trans"][k]))
            verts, faces = posed.vertices[0].double().numpy(), hand.faces.numpy()
            row: dict[str, float] = {}
            start = time.perf_counter()
            result = physics.hold_test(drop, verts, faces, hand.part_labels.numpy())
            row["held"], row["held down"] = result.directions_held, float(result.held_down)
            row["t hold"] = time.perf_counter() - start
            start = time.perf_counter()
            row["drop -y 35"] = -drop.displacement(verts, faces, (35,))[0]      # negated: higher is better
            row["t drop -y 35"] = time.perf_counter() - start
            gravities = list(physics.HOLD_GRAVITIES.values())
            for steps in (12, 24, 35):
                start = time.perf_counter()
                runs = drop.displacements(verts, faces, gravities, (steps,))
                row[f"six {steps}"] = -float(sum(min(r[0], physics.HOLD_LIMIT_CM) for r in runs))
                row[f"t six {steps}"] = time.perf_counter() - start
            start = time.perf_counter()
            contacts = metrics.digit_contacts(verts, hand.part_labels.numpy(), obj.vertices, obj.faces)
            row["t contacts"] = time.perf_counter() - start
            for mu in (0.5, 1.0, 3.0):
                start = time.perf_counter()
                row[f"wrench mu {mu:g}"] = metrics.wrench_quality(contacts, centre, reach, mu)
                row[f"t wrench mu {mu:g}"] = time.perf_counter() - start + row["t contacts"]
            row["digits"] = float(sum(d != "palm" for d in contacts))
            kind = metrics.grasp_type(verts, hand.part_labels.numpy(), posed.keypoints[0].double().numpy(),
                                      obj.vertices, obj.faces)
            row["opposition"] = float(kind.thumb_opposition)
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=12)
    parser.add_argument("--per-object", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--grasps", type=Path, default=GRASPS)
    args = parser.parse_args()

    from cgen_tool.objects.library import library

    specs = library("val")
    families: dict[str, list[str]] = {}
    for spec in specs:
        families.setdefault(spec.name.split("/")[0], []).append(spec.name)
    order = [names[i] for i in range(max(map(len, families.values()))) for names in families.values() if i < len(names)]
    names = order[:args.objects]
    rows: list[dict[str, float]] = []
    with cf.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(measure_object, n, args.per_object, str(args.grasps)) for n in names]
        for name, future in zip(names, futures):
            got = future.result()
            rows += got
            print(f"{name}: held in all six {np.mean([r['held'] == 6 for r in got]):.0%}", flush=True)
    held = np.array([r["held"] for r in rows])
    print(f"\n{len(rows)} grasps on {len(names)} objects: held in all six {np.mean(held == 6):.0%}, "
          f"in >= 3 {np.mean(held >= 3):.0%}, along -y {np.mean([r['held down'] for r in rows]):.0%} "
          f"(six-direction test {np.mean([r['t hold'] for r in rows]):.2f} s a grasp)")
    print(f"{'measure':<16} {'AUC all six':>12} {'AUC >= 3':>10} {'Spearman':>9} {'ms a grasp':>11}")
    for row in rows:   # the two best alone, combined by rank: does the wrench add to the drop test?
        row["t drop + wrench 1"] = row["t drop -y 35"] + row["t wrench mu 1"]
    combined = rankdata([r["drop -y 35"] for r in rows]) + rankdata([r["wrench mu 1"] for r in rows])
    for row, value in zip(rows, combined):
        row["drop + wrench 1"] = float(value)
    for key in ("drop -y 35", "six 12", "six 24", "six 35", "wrench mu 0.5", "wrench mu 1", "wrench mu 3",
                "drop + wrench 1", "digits", "opposition"):
        scores = np.array([r[key] for r in rows])
        timing = np.mean([r.get(f"t {key}", 0.0) for r in rows]) * 1000
        rho = spearmanr(scores, held).correlation
        print(f"{key:<16} {auc(scores, held == 6):>12.3f} {auc(scores, held >= 3):>10.3f} {rho:>9.3f} {timing:>11.1f}")


if __name__ == "__main__":
    main()
