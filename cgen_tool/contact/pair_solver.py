"""Two hands fitted at once to one object's two-hand maps (32 part labels).

A two-hand map (:func:`~cgen_tool.contact.maps.compute_pair_maps`) labels every object point
with a part of the right hand (0..15) or of the left hand (16..31). :func:`split_pair_maps`
turns it into each hand's own one-hand maps, and :class:`PairSolver` fits both hands in one
batch of :class:`~cgen_tool.contact.solver.ContactSolver`: the right hands as they are, the
left hands as mirrored right hands on the mirrored object (as one left hand is solved). Each
hand has the one-hand losses (contact, direction, penetration, object, joint limits,
self-penetration) and its own starts; once each hand has kept its best start, the pair is
tied by the hand-hand term (:class:`~cgen_tool.contact.hand_hand.HandHandTerm`: each hand's
watched vertices against the other's piecewise SDF, both ways), weighed as penetration.
"""

from __future__ import annotations

import numpy as np
import torch

from cgen_tool.contact.hand_hand import HandHandTerm
from cgen_tool.contact.solver import (ContactSolver, SolverPreset, _mirror_maps, _Targets, _to_input, check_maps,
                                      load_solver_preset)
from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MIRROR, NUM_JOINTS
from cgen_tool.core.types import ContactMaps, Grasp
from cgen_tool.hand.model import HandPose
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.objects.sdf import ObjectSDF

PAIR_PARTS = 2 * NUM_JOINTS
# Contact-weighted points of a hand's map (of 2048 on the object) from which it counts as touching in full.
FULL_CONTACT_POINTS = 20.0


def split_pair_maps(maps: ContactMaps) -> tuple[ContactMaps, ContactMaps]:
    """A two-hand map -> (the right hand's maps, the left hand's maps), one-hand maps in the
    object's frame: each keeps the contact of its own parts (the other's points read 0), and
    the left one's directions are turned into the left hand's own frames."""
    part = np.asarray(maps.part)
    if part.min() < 0 or part.max() >= PAIR_PARTS:
        raise CgenError(f"two-hand maps: part labels must lie in 0..{PAIR_PARTS - 1}")
    right = part < NUM_JOINTS
    contact = np.asarray(maps.contact)
    return (ContactMaps(maps.points, maps.normals, np.where(right, contact, 0.0), np.where(right, part, 0),
                        maps.direction),
            ContactMaps(maps.points, maps.normals, np.where(right, 0.0, contact),
                        np.where(right, 0, part - NUM_JOINTS), np.asarray(maps.direction) @ MIRROR))


def pair_support(maps: ContactMaps, up: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> float:
    """How well a two-hand map's contacts could hold the object with both hands static, 0 to 1,
    from each hand's contact-weighted mean surface normal: 1 where the hands press against
    each other (opposed normals) or both carry it from below (normals pointing down), 0 where
    they press the same way; scaled down where a hand touches at fewer than
    :data:`FULL_CONTACT_POINTS` points (0 below one). A two-contact stand-in for force
    closure, cheap enough to rank maps before any hand is solved."""
    mean_normals, touching = [], []
    for one in split_pair_maps(maps):
        weight = np.clip(np.asarray(one.contact, np.float64), 0.0, 1.0)
        if weight.sum() < 1.0:
            return 0.0
        mean = weight @ np.asarray(one.normals, np.float64)
        mean_normals.append(mean / max(float(np.linalg.norm(mean)), 1e-9))
        touching.append(min(1.0, float(weight.sum()) / FULL_CONTACT_POINTS))
    right, left = mean_normals
    down = -np.asarray(up, np.float64)
    squeeze = max(0.0, -float(right @ left))
    carry = max(0.0, float(right @ down)) * max(0.0, float(left @ down))
    return max(squeeze, carry) * min(touching)


def contact_centres(maps: ContactMaps) -> np.ndarray:
    """``[6]`` metres: where each hand of a two-hand map touches, the contact-weighted mean of
    its points (right, then left; the origin for a hand with no contact). What tells apart
    maps that put the hands at different places, before any hand is solved."""
    centres = []
    for one in split_pair_maps(maps):
        weight = np.clip(np.asarray(one.contact, np.float64), 0.0, 1.0)
        centres.append(weight @ np.asarray(one.points, np.float64) / max(float(weight.sum()), 1e-9))
    return np.concatenate(centres)


def mirrored_pose(posed: HandPose) -> HandPose:
    """Posed hands reflected through z: mirrored right hands become the left hands they stand for."""
    m = torch.as_tensor(MIRROR, dtype=posed.vertices.dtype)
    return HandPose(vertices=posed.vertices @ m, joint_rotations=m @ posed.joint_rotations @ m,
                    joint_positions=posed.joint_positions @ m, keypoints=posed.keypoints @ m)


def _rows(posed: HandPose, rows: slice) -> HandPose:
    return HandPose(vertices=posed.vertices[rows], joint_rotations=posed.joint_rotations[rows],
                    joint_positions=posed.joint_positions[rows], keypoints=posed.keypoints[rows])


class PairSolver:
    """Reusable: a right-hand :class:`ContactSolver`, its mirror's part SDFs and the hand-hand term."""

    def __init__(self, solver: ContactSolver):
        self.solver = solver
        left_sdf = cached_hand_sdf(solver.hand.mirrored(), solver.shape)
        self.term = HandHandTerm.for_hands(solver.sdf, left_sdf, shape_a=solver.shape, shape_b=solver.shape)

    def solve(self, maps: list[ContactMaps], preset: SolverPreset | str = "balanced", seed: int = 0,
              object_sdf: ObjectSDF | None = None) -> list[tuple[Grasp, Grasp]]:
        """One ``(right, left)`` pair of grasps per two-hand map, each hand with its own scores
        and ``hand_hand_depth_mm``, the deepest watched vertex of either hand in the other."""
        preset = load_solver_preset(preset) if isinstance(preset, str) else preset
        split = [split_pair_maps(m) for m in maps]
        rights, lefts = [r for r, _ in split], [left for _, left in split]
        for side, one in (("right", rights), ("left", lefts)):
            try:
                check_maps(one)
            except CgenError as exc:
                raise CgenError(f"two-hand maps, the {side} hand's: {exc}") from None
        solver, dtype = self.solver, self.solver.hand.dtype
        lefts_mirrored = [_mirror_maps(m) for m in lefts]       # a left hand is solved mirrored
        generator = torch.Generator().manual_seed(seed)
        prepared = [solver.prepare(_to_input(one, dtype), preset, generator) for one in (rights, lefts_mirrored)]
        (targets_r, rot_r, trans_r, angles_r, k), (targets_l, rot_l, trans_l, angles_l, _) = prepared
        n = len(maps)
        mirror = torch.as_tensor(MIRROR, dtype=dtype)
        inside = None
        if object_sdf is not None:
            def inside(v: torch.Tensor) -> torch.Tensor:      # right rows in the object's frame, left ones mirrored
                half = len(v) // 2
                return torch.cat([object_sdf(v[:half]), object_sdf(v[half:] @ mirror)])

        def coupling(posed: HandPose) -> torch.Tensor:
            right, left = _rows(posed, slice(0, n)), mirrored_pose(_rows(posed, slice(n, 2 * n)))
            penalty = self.term.distances(right, left).penetration()   # [n] metres
            return torch.cat([penalty, penalty]) / 2                    # each hand carries half

        rot, trans, angles, terms = solver.fit(
            _Targets.cat(targets_r, targets_l), torch.cat([rot_r, rot_l]), torch.cat([trans_r, trans_l]),
            torch.cat([angles_r, angles_l]), k, preset, inside, coupling=coupling)
        with torch.no_grad():
            posed = solver.hand.skin(solver.hand.pose_from_angles(rot, angles), solver.shape, trans)
            depth_mm = self.term.distances(_rows(posed, slice(0, n)),
                                           mirrored_pose(_rows(posed, slice(n, 2 * n)))).depth() * 1000.0
        halves = [{name: value[rows] for name, value in terms.items()} for rows in (slice(0, n), slice(n, 2 * n))]
        right = solver.grasps(rights, "right", rot[:n], trans[:n], angles[:n], halves[0])
        left = solver.grasps(lefts_mirrored, "left", rot[n:], trans[n:], angles[n:], halves[1])
        for r, left_grasp, d in zip(right, left, depth_mm.tolist()):
            r.scores["hand_hand_depth_mm"] = left_grasp.scores["hand_hand_depth_mm"] = d
        return list(zip(right, left))
