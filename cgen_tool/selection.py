"""Keeping the generated grasps that hold the object.

A sampled contact map can be plausible point by point and still give a hand that the
object slips out of: contacts all on one side, or touching without pressing. The
synthesiser that made the training data rejects such hands with a drop test; generation
does the same at the end, as a grasp planner would. It solves more candidates than were
asked for and keeps those that best hold the object in the evaluation's drop test
(:class:`cgen_tool.metrics.DropTest`, gravity -y), weighed against how much of the hand
the object sinks into (holding by penetrating is not holding).

Ranking by hold alone keeps the hands that hold alike: many candidates are near copies
of one safe grasp. So the choice is greedy instead (maximal marginal relevance): the
best-holding grasp first, then each time the one that best trades holding against its
distance to the nearest hand already kept, measured on the keypoints the diversity
metric clusters (:func:`cgen_tool.metrics.canonical_keypoints`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from . import metrics
from .evaluation import posed_hand
from .grasp import Grasp, ObjectMesh
from .hand_asset import MIRROR
from .hand_model import HandModel

# cm of drop-test displacement one cm³ of penetration costs. Measured with the first
# model on 10 validation objects, 10 kept of 20: 0.1 keeps the most holding grasps
# (2.19 cm, 2.72 cm³), 0.5 the least penetrating (2.44 cm, 1.77 cm³); 0.3 balances them.
PENETRATION_WEIGHT_CM = 0.3
# The metric's 1 mm grid takes ~0.14 s a hand; 3 mm reads within ~0.3 cm³ of it in a quarter of that.
RANKING_VOXEL_M = 0.003
# cm of hold score one cm of spread is worth (distance to the nearest kept hand, 63-d
# canonical keypoints). Measured with the epoch-10 model on 10 validation objects, 20 kept
# of 40: 0 (hold alone) gives entropy 2.78, cluster size 4.26 cm, 2.02 cm³, 1.11 cm;
# 0.3 gives 2.86, 4.38 cm, 1.99 cm³, 1.14 cm; 1.0 gives 2.81, 4.56 cm, 2.36 cm³, 1.19 cm.
SPREAD_WEIGHT_PER_CM = 0.3


def hold_scores(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                keep: int | None = None) -> np.ndarray:
    """``[K]`` drop-test displacement (cm) plus weighted penetration volume (cm³) per grasp,
    lower is better; each grasp gets a ``sim_displacement_cm`` score, and a
    ``penetration_volume_cm3`` one where it was measured. With ``keep``, the volume (the
    costly part) is measured only while it can still decide which ``keep`` grasps are
    best, and the others read +inf. An open mesh has no inside: the drop test alone ranks."""
    faces = {side: hand_for(side).faces.numpy() for side in {g.side for g in grasps}}
    vertices = []
    with torch.no_grad():
        for grasp in grasps:
            vertices.append(posed_hand(grasp, hand_for(grasp.side)).vertices[0].numpy().astype(np.float64))
    with metrics.DropTest(obj.vertices, obj.faces) as drop:
        moved = np.array([drop.displacement(v, faces[g.side], (35,), metrics.GRAVITY)[0] for g, v in zip(grasps, vertices)])
    scores = np.full(len(grasps), np.inf)
    for i in np.argsort(moved, kind="stable"):
        grasps[i].scores["sim_displacement_cm"] = float(moved[i])
        if keep is not None and np.sum(scores <= moved[i]) >= keep:
            continue    # penetration only adds: this one cannot beat the best `keep` any more
        try:
            volume = metrics.penetration_volume(vertices[i], faces[grasps[i].side], obj.vertices, obj.faces,
                                                voxel=RANKING_VOXEL_M)
        except ValueError:
            volume = 0.0
        grasps[i].scores["penetration_volume_cm3"] = float(volume)
        scores[i] = moved[i] + PENETRATION_WEIGHT_CM * volume
    return scores


def pose_features(grasps: list[Grasp], hand_for: Callable[[str], HandModel]) -> np.ndarray:
    """``[K, 63]`` canonical keypoints in cm, left hands mirrored: how the diversity metric
    tells hand poses apart, wherever the hand is on the object."""
    keypoints = []
    for grasp in grasps:
        kp = posed_hand(grasp, hand_for(grasp.side)).keypoints[0].numpy().astype(np.float64)
        keypoints.append(kp @ MIRROR if grasp.side == "left" else kp)
    return (metrics.canonical_keypoints(np.stack(keypoints)) * metrics.M_TO_CM).reshape(len(grasps), -1)


def spread_choice(scores: np.ndarray, features: np.ndarray, keep: int, weight: float) -> np.ndarray:
    """Indices of ``keep`` rows chosen greedily: the lowest score first, then each time the
    row with the lowest ``score - weight * distance to the nearest chosen row``."""
    chosen = [int(np.argmin(scores))]
    nearest = np.linalg.norm(features - features[chosen[0]], axis=1)
    while len(chosen) < keep:
        cost = scores - weight * nearest
        cost[chosen] = np.inf
        chosen.append(int(np.argmin(cost)))
        nearest = np.minimum(nearest, np.linalg.norm(features - features[chosen[-1]], axis=1))
    return np.array(chosen)


def keep_holding(obj: ObjectMesh, grasps: list[Grasp], keep: int, hand_for: Callable[[str], HandModel],
                 spread_weight: float = SPREAD_WEIGHT_PER_CM) -> list[Grasp]:
    """``keep`` grasps of ``grasps`` that hold ``obj`` well (:func:`hold_scores`) and differ
    from each other (:func:`spread_choice`; ``spread_weight`` 0: the best holding alone),
    in their original order; all of them when there are no more than ``keep``."""
    if keep >= len(grasps):
        return list(grasps)
    if spread_weight == 0:
        scores = hold_scores(obj, grasps, hand_for, keep)
        return [grasps[i] for i in np.sort(np.argsort(scores, kind="stable")[:keep])]
    scores = hold_scores(obj, grasps, hand_for)
    chosen = spread_choice(scores, pose_features(grasps, hand_for), keep, spread_weight)
    return [grasps[i] for i in np.sort(chosen)]
