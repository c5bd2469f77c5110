"""Benchmark: the contact solver, 20 samples on one object vs one sample, same run.

    python bench/solver.py [--preset balanced] [--samples 20]

The maps come from hand-placed ground truth (a hand resting on a box at a random
placement, varied finger poses), so the figure measures the solver alone. Prints
seconds per call and per grasp, and the ratio to the 1 s-per-grasp target.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import trimesh

from cgen_tool.contact.maps import maps_for_grasp
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import load_pose
from cgen_tool.contact.solver import ContactSolver

TARGET_S_PER_GRASP = 1.0


def hand_placed_maps(hand: HandModel, solver: ContactSolver, n: int, seed: int):
    """``n`` maps of hands resting on one box, each at its own random wrist placement and finger pose."""
    g = torch.Generator().manual_seed(seed)
    box = trimesh.creation.box([0.12, 0.03, 0.09])
    relaxed = load_pose("relaxed", hand)
    palm = hand.skin(relaxed).vertices[0].numpy()[hand.part_labels.numpy() == 0]
    box.apply_translation([palm[:, 0].mean() + 0.02, palm[:, 1].min() - 0.015, palm[:, 2].mean()])
    points, face = trimesh.sample.sample_surface(box, 2048, seed=seed)
    points, normals = points.astype(np.float32), box.face_normals[face].astype(np.float32)
    out = []
    for _ in range(n):
        angles = hand.angles(relaxed) + torch.randn(1, 15, 3, generator=g) * 0.1
        pose = hand.pose_from_angles(torch.zeros(1, 3), hand.limits.clamp(angles))
        shift = torch.randn(1, 3, generator=g) * 0.005
        out.append(maps_for_grasp(points - shift[0].numpy(), normals, hand.skin(pose), solver.sdf))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--samples", type=int, default=20)
    args = parser.parse_args()

    hand = HandModel.builtin()
    solver = ContactSolver(hand)
    maps = hand_placed_maps(hand, solver, args.samples, seed=0)
    solver.solve(maps[:1], preset="fast")  # warm-up

    start = time.perf_counter()
    solver.solve(maps[:1], preset=args.preset)
    single = time.perf_counter() - start
    start = time.perf_counter()
    solver.solve(maps, preset=args.preset)
    batch = time.perf_counter() - start
    per_grasp = batch / args.samples
    print(f"threads {torch.get_num_threads()}, preset {args.preset}")
    print(f"1 sample      : {single:6.2f} s")
    print(f"{args.samples} samples    : {batch:6.2f} s  ({per_grasp:.2f} s per grasp, "
          f"{single / per_grasp:.1f}x the single-sample rate)")
    print(f"per grasp / {TARGET_S_PER_GRASP:.0f} s target = {per_grasp / TARGET_S_PER_GRASP:.2f}")


if __name__ == "__main__":
    main()
