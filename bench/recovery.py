"""Benchmark: recover ground-truth grasps from their own maps (maps -> solver -> hand).

    python bench/recovery.py DATASET [--grasps 50] [--objects 10] [--preset balanced]

DATASET is a synthesis folder (``cgen-tool synth``); the figures in the notes use ten
held-out objects, made with::

    cgen-tool synth --out data/val10b --per-object 20 --workers 2 --seed 0 \
        --objects pybullet/mug --objects pybullet/duck --objects pybullet/bunny \
        --objects pybullet/teddy --objects pybullet/torus --objects pybullet/toy_cylinder \
        --objects bottle/100000 --objects mug/100001 --objects tool/100002 --objects capsule/100003

For each ground-truth grasp its maps are computed, the solver starts from scratch, and
the solved hand is compared with the ground truth: EPE (cm), AUC over 0-5 cm, F-score at 5 mm and 15 mm, seconds
per grasp. ContactGen reports EPE 1.49 cm, AUC 0.77, F@5mm 0.55, F@15mm 0.91 with MANO.
It also checks what every solved hand must satisfy: joint angles inside the anatomical
limits, and no finger deeper than 2 mm inside another part of the hand.

With ``--physics`` the solved hands and their ground truth are also measured as grasps
(penetration volume, contact ratio, simulation displacement, pooled entropy and cluster
size; :mod:`cgen_tool.evaluation.report`): whether maps that are exactly right give a hand that
holds the object and keeps the ground truth's variety of finger poses, which separates
the solver's share of a generated grasp's instability or sameness from the model's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from cgen_tool.synth import store as dataset
from cgen_tool.evaluation import report as evaluation
from cgen_tool.contact.maps import maps_for_grasp
from cgen_tool.core.hand_layout import POSE_DIM
from cgen_tool.hand.model import HandModel
from cgen_tool.learn.maps_build import read_object_grasps
from cgen_tool.measure.metrics import recovery_metrics
from cgen_tool.contact.solver import ContactSolver


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--grasps", type=int, default=50)
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--physics", action="store_true", help="also measure both sets as grasps")
    args = parser.parse_args()

    hand = HandModel.builtin()
    solver = ContactSolver(hand)
    s = hand.shape_dim
    objects = list(read_object_grasps(args.dataset))
    chosen = objects[:: max(1, len(objects) // args.objects)][: args.objects]
    per_object = -(-args.grasps // len(chosen))
    rows, seconds, penetration_mm, outside_limits = [], 0.0, [], 0
    solved_by_object = {}
    for name, points, normals, params in chosen:
        p = torch.as_tensor(params[:per_object], dtype=hand.dtype)
        with torch.no_grad():
            gt = hand.skin(p[:, :POSE_DIM], p[:, POSE_DIM:POSE_DIM + s], p[:, POSE_DIM + s:])
        maps = [maps_for_grasp(points, normals, type(gt)(*(t[k:k + 1] for t in
                               (gt.vertices, gt.joint_rotations, gt.joint_positions, gt.keypoints))), solver.sdf)
                for k in range(len(p))]
        start = time.perf_counter()
        solved = solver.solve(maps, preset=args.preset)
        seconds += time.perf_counter() - start
        t = lambda a: torch.as_tensor(np.stack(a), dtype=hand.dtype)  # noqa: E731
        with torch.no_grad():
            pose = t([g.pose for g in solved])
            pred = hand.skin(pose, t([g.shape for g in solved]), t([g.trans for g in solved]))
            outside_limits += int((hand.limit_violation(pose) > 1e-8).sum())
        penetration_mm += [g.scores["self_depth_mm"] for g in solved]
        solved_by_object[name] = solved
        for k in range(len(solved)):
            rows.append(recovery_metrics(pred.vertices[k].numpy(), gt.vertices[k].numpy()))
        print(f"{name:28s} {len(solved)} grasps, EPE {np.mean([r['epe'] for r in rows[-len(solved):]]):.2f} cm")
    n = len(rows)
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
    print(f"{n} grasps on {len(chosen)} objects, preset {args.preset}")
    print(f"EPE {mean['epe']:.2f} cm   AUC {mean['auc']:.3f}   F@5mm {mean['f5mm']:.3f}   F@15mm {mean['f15mm']:.3f}")
    print(f"{seconds / n:.2f} s per grasp (batched per object)")
    print(f"finger-finger penetration: max {max(penetration_mm):.2f} mm, mean {np.mean(penetration_mm):.2f} mm "
          f"(limit 2 mm); {outside_limits} of {n} hands outside the joint limits")
    print("paper (MANO, GRAB): EPE 1.49 cm, AUC 0.77, F@5mm 0.55, F@15mm 0.91")
    if args.physics:
        truth = [item for item in dataset.object_grasps(args.dataset, per_object) if item[0] in solved_by_object]
        as_grasps = {"ground truth": truth,
                     "solved": [(name, mesh, solved_by_object[name]) for name, mesh, _ in truth]}
        for label, items in as_grasps.items():
            o = evaluation.evaluate_objects(items)["overall"]
            diversity = (f", entropy {o['entropy_pooled']:.2f}, cluster size {o['cluster_size_pooled']:.2f} cm (pooled)"
                         if "entropy_pooled" in o else "")
            print(f"{label:13s}: penetration {o['penetration_volume']:.2f} cm3, contact {o['contact']:.2f}, "
                  f"simulation displacement {o['simulation_displacement']:.2f} +- "
                  f"{o['simulation_displacement_std']:.2f} cm{diversity}")


if __name__ == "__main__":
    main()
