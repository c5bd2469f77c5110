"""Keeping the generated grasps that hold the object.

A sampled contact map can be plausible point by point and still give a hand that the
object slips out of: contacts all on one side, or touching without pressing. The
synthesiser that made the training data rejects such hands with a drop test; generation
does the same at the end, as a grasp planner would. It solves more candidates than were
asked for and keeps those that best hold the object in simulation (pybullet,
:mod:`cgen_tool.measure.physics`), weighed against how much of the hand the object sinks into
(holding by penetrating is not holding).

A -y drop cannot tell a hand that holds from every side from one the object rests in, so every
candidate goes through a stand-in for the hold test itself: the six-direction test with each
hand part its convex hull, which Bullet steps some twenty-five times faster than the test's
triangle meshes. How far the object moved, capped at the hold limit and weighed more along down
(:func:`hull_hold_cm`), is charged for what the contacts say: :data:`NO_OPPOSITION_CM` where the
thumb opposes no finger (:class:`~cgen_tool.measure.metrics.GraspType`; a palm under the object
or a hand beside it is rarely what a person would do), less :data:`WRENCH_BONUS_CM` a unit of the
contact wrenches' quality (:func:`~cgen_tool.measure.metrics.wrench_quality`: how well the
contacts resist pushes and twists every way). A static hand holds every way only what it pinches
or cages from all sides (docs/architecture.md, the hold test). The candidates come in rounds, in
a :class:`CandidatePool`: ``generate`` solves more while too few hold along down. Only the kept
grasps are dropped along -y as the papers drop them (reported as ``sim_displacement_cm``). The
figures are in the constants' comments (``bench/hold_selection.py``, ``bench/hold_predictor.py``).

Ranking by hold alone keeps the hands that hold alike: many candidates are near copies
of one safe grasp. So the choice is greedy instead (maximal marginal relevance): the
best-holding grasp first, then each time the one that best trades holding against its
distance to the nearest hand already kept, measured on the keypoints the diversity
metric clusters (:func:`cgen_tool.measure.metrics.canonical_keypoints`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cgen_tool.measure import metrics, physics
from cgen_tool.hand.model import right_hand_keypoints
from cgen_tool.core.forking import forked_map
from cgen_tool.core.geometry import joined_meshes
from cgen_tool.core.types import Grasp, ObjectMesh, sample_groups
from cgen_tool.generation.region import FINGERS_IN_REGION, Region
from cgen_tool.hand.model import HandModel, HandPose

# cm of drop-test displacement one cm³ of penetration costs. Since the solver keeps hands
# out of the object (its object term), the weight hardly matters: on one object of each
# validation family, 20 kept of 40 (spread weight 0.5), 0.6 gives 0.47 cm³ and 2.14 cm,
# 0.3 gives 0.53 cm³ and 2.12 cm, 0.1 gives 0.56 cm³ and 2.11 cm.
PENETRATION_WEIGHT_CM = 0.3
# The metric's 1 mm grid takes ~0.14 s a hand; 3 mm reads within ~0.3 cm³ of it in a quarter of that.
RANKING_VOXEL_M = 0.003
# cm of hold score a hand pays whose thumb opposes no finger. Measured with the hold test's
# hand as one body (before HOLD_CONTACT_ERP and a body per part): on the 480 candidates of
# bench/hold_selection.py (60 on the first object of each of eight validation families, 20
# kept; entropy the mean over twelve K-means seeds), 0 keeps 80.6 % opposed, 20.0 % held in all
# six directions, 40.0 % in at least three, 40.6 % along down, entropy 2.858; 3 keeps 95.0 %
# opposed, 20.0 %, 43.1 %, 43.1 %, entropy 2.842; 1 keeps 87.5 % opposed, 10 all of them. On
# eleven objects it was not chosen on (pybullet's duck and one other object of each of ten
# families, 20 grasps each, seed 0), 3 against none: 92.7 % opposed against 75.0 %, held in all
# six directions 15.9 % against 13.2 %, along down 42.7 % against 37.3 %, penetration 0.35 cm³
# both, entropy 2.874 against 2.872, clusters 5.08 against 5.35 cm.
NO_OPPOSITION_CM = 3.0
# cm of hold score a unit of contact wrench quality earns (friction 1, torques about the
# object's vertex centroid over its half-diagonal), and how many times as many candidates as
# are kept the six drops rank again (35 steps each, the drop test's protocol). Measured with
# the hold test of a body per part (bench/hold_selection.py, 20 kept of 60 on the first object
# of each of eight validation families | on its eleven HELD_OUT objects; entropy the mean of
# twelve K-means seeds): the -y drop and the opposition charge alone keep 42.5 | 37.3 % held
# in all six directions, 79.4 | 71.4 % in at least three, 68.8 | 64.1 % along down, entropy
# 2.842 | 2.866; with the bonus 48.8 | 40.0 %, 81.2 | 72.7 %, 71.2 | 67.3 %, 2.838 | 2.857; the
# two stages 53.8 | 43.2 %, 86.2 | 75.5 %, 73.1 | 67.7 %, 2.851 | 2.875, penetration 0.48 | 0.37
# cm³ against 0.42 | 0.35. The full test as the score (an oracle) keeps 65.0 | 55.0 %. Ranking
# every candidate by the six drops gains nothing more (53.8 | 41.4 %) at twice the simulation;
# drops at 1/60 s steps cost a third but keep 52.5 | 40.5 %; per-part drops predict worse. The
# five drops cost about 0.5 s a candidate, 0.77 s on pybullet's mug (its 20 grasps: the
# selection 7.6-8.7 s -> 21.9-22.8 s, of 29-35 s -> 45-47 s end to end).
WRENCH_BONUS_CM = 10.0
# How much more than each of the six directions the stand-in weighs down (the
# object's -y): along down is where a grasp is used. Measured on the grasps the model generated
# for 26 validation objects (two of each family) and the full test's verdicts on them
# (bench/hold_predictor.py; AUC: the area under the ROC curve, the mean within an object, then
# pooled in brackets). On the first 8 of each object the stand-in was chosen among drops of 35
# to 240 steps, with and without HOLD_CONTACT_ERP; on the next 12 (312 grasps) its capped mean
# alone tells those held in all six directions from the others at 0.87 (0.85), where the six
# 35-step drops of the one-body hand it replaces give 0.67 (0.83). With the charges and bonus
# above in the score, along down: 0.81 (0.85) at this weight, 0.80 at 1, 0.75 at 0, against
# 0.65 (0.82) for the six drops; all six 0.85 (0.86), 0.85, 0.83, against 0.68 (0.84). It costs
# 0.6 s of CPU a candidate at 50 solver iterations (0.4 s at 20: physics.STAND_IN_SOLVER_ITERATIONS),
# the six drops 1.1 s, the test itself some 10 s.
DOWN_WEIGHT = 2.0
# cm of hold score one cm of spread is worth (distance to the nearest kept hand, 63-d
# canonical keypoints). On one object of each validation family, 20 kept of 60: 0 (hold
# alone) gives entropy 2.89, cluster size 4.78 cm and displacement 1.35 cm; 0.5 gives
# 2.91, 5.06 cm and 1.45 cm; the synthesised grasps on those objects: 2.84 and 3.98 cm.
# (On the ten easiest, 20 of 40, 1.0 gave clusters of 4.39 cm against 4.37 at 0.5, and
# entropy 2.80 against 2.85.)
SPREAD_WEIGHT_PER_CM = 0.5
# cm of hold score one cm³ of the two hands inside each other costs: a pair whose hands pass
# through each other is worse than one that lets the object move a centimetre.
HAND_HAND_WEIGHT_CM = 2.0
# The spread over two-hand pairs, per cm of pair_features (126 values: both hands and where
# one is from the other, so pairs lie about three times as far apart as one hand's grasps).
# On the 60 candidates of a held-out bar, 20 kept: 0.5 kept pairs dropping 2.56 cm on average
# (55 % held), 0.2 1.18 cm (80 %), 0.1 1.03 cm (85 %) with pairs 60 cm apart against 67 at 0.5,
# 0.05 0.53 cm (95 %) but only 48 cm apart.
PAIR_SPREAD_WEIGHT_PER_CM = 0.1
# cm of hold score for each hand of a pair that does not touch the object (within 2 mm):
# such a hand holds nothing, whatever the drop test says of the other.
NOT_TOUCHING_CM = 5.0


def hold_scores(obj: ObjectMesh, grasps: list[Grasp], posed: list[HandPose], hand_for: Callable[[str], HandModel],
                processes: int | None = None, drop: physics.DropTest | None = None) -> np.ndarray:
    """``[K]`` hold score per grasp by the papers' -y drop (:func:`weighed_hold`), given each one
    ``posed`` (:meth:`~cgen_tool.hand.model.HandModel.skin_grasp`), lower is better; each grasp gets
    ``sim_displacement_cm`` and the scores of :func:`contact_scores`. ``drop``: the object's drop
    test, when the caller has it (else decomposed here)."""
    contact_scores(obj, grasps, posed, hand_for, processes)
    drop_scores(obj, grasps, posed, hand_for, processes, drop)
    return weighed_hold(grasps)


def contact_scores(obj: ObjectMesh, grasps: list[Grasp], posed: list[HandPose], hand_for: Callable[[str], HandModel],
                   processes: int | None = None) -> None:
    """Each grasp's ``penetration_volume_cm3``, ``wrench_quality`` and grasp type scores, the terms
    :func:`weighed_hold` adds to a drop. An open mesh has no inside: its penetration reads 0.
    Each candidate is measured in one of ``processes`` forked workers (default: as many as torch
    has threads), since pybullet holds the interpreter while it steps (:func:`forking.forked_map`)."""
    measured = forked_map(_contact_measures, _hand_arrays(grasps, posed, hand_for),
                          (obj, metrics.wrench_frame(obj.vertices)), processes)
    for grasp, (volume, quality, kind) in zip(grasps, measured):
        grasp.scores.update(penetration_volume_cm3=float(volume), wrench_quality=float(quality), **_type_scores(kind))


def drop_scores(obj: ObjectMesh, grasps: list[Grasp], posed: list[HandPose], hand_for: Callable[[str], HandModel],
                processes: int | None = None, drop: physics.DropTest | None = None) -> None:
    """Each grasp's ``sim_displacement_cm``: the papers' drop test (-y, 35 steps, the hand one
    static body), in forked workers as :func:`contact_scores`."""
    hands = [(v, f) for v, f, _, _ in _hand_arrays(grasps, posed, hand_for)]
    with _drop_test(obj, drop) as test:   # workers inherit the decomposed object
        moved = forked_map(_dropped, hands, test, processes)
    for grasp, cm in zip(grasps, moved):
        grasp.scores["sim_displacement_cm"] = float(cm)


def _drop_test(obj: ObjectMesh, drop: physics.DropTest | None) -> contextlib.AbstractContextManager:
    """``drop`` as a context that leaves it open, or the object's own drop test, closed after."""
    return contextlib.nullcontext(drop) if drop is not None else physics.DropTest(obj.vertices, obj.faces)


def _hand_arrays(grasps: list[Grasp], posed: list[HandPose], hand_for: Callable[[str], HandModel]
                 ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Each posed candidate as ``(vertices, faces, part labels, keypoints)``, for the workers."""
    return [(p.vertices[0].numpy().astype(np.float64), hand_for(g.side).faces.numpy(),
             hand_for(g.side).part_labels.numpy(), p.keypoints[0].numpy()) for g, p in zip(grasps, posed)]


def _contact_measures(shared: tuple[ObjectMesh, tuple[np.ndarray, float]],
                      hand: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
                      ) -> tuple[float, float, metrics.GraspType]:
    """(penetration volume in cm³, contact wrench quality, grasp type) of one candidate
    ``(vertices, faces, part labels, keypoints)`` on the ``(object, its wrench frame)``."""
    obj, (centre, reach) = shared
    vertices, faces, labels, keypoints = hand
    try:
        volume = metrics.penetration_volume(vertices, faces, obj.vertices, obj.faces, voxel=RANKING_VOXEL_M)
    except ValueError:   # an open object mesh: no inside
        volume = 0.0
    contacts = metrics.digit_contacts(vertices, labels, obj.vertices, obj.faces)
    quality = metrics.wrench_quality(contacts, centre, reach)
    return volume, quality, metrics.grasp_type(vertices, labels, keypoints, obj.vertices, obj.faces, contacts)


def _dropped(drop: physics.DropTest, hand: tuple[np.ndarray, np.ndarray]) -> float:
    return drop.displacement(*hand, (physics.DROP_STEPS,), physics.GRAVITY)[0]


def stand_in_tests(obj: ObjectMesh, grasps: list[Grasp], posed: list[HandPose], hand_for: Callable[[str], HandModel],
                   processes: int | None = None, drop: physics.DropTest | None = None) -> list[physics.HoldTest]:
    """The hold test's stand-in (each hand part its convex hull:
    :func:`~cgen_tool.measure.physics.hold_test`, ``stand_in``) of each grasp, in forked workers
    as :func:`contact_scores`."""
    hands = [(v, f, labels) for v, f, labels, _ in _hand_arrays(grasps, posed, hand_for)]
    with _drop_test(obj, drop) as test:
        return forked_map(_hull_hold, hands, test, processes)


def _hull_hold(drop: physics.DropTest, hand: tuple[np.ndarray, np.ndarray, np.ndarray]) -> physics.HoldTest:
    return physics.hold_test(drop, *hand, stand_in=True)


def hull_hold_cm(test: physics.HoldTest, down_weight: float | None = None) -> float:
    """The stand-in's ranking figure (cm; 0: held still every way): the mean over the directions
    of the displacement capped at :data:`~cgen_tool.measure.physics.HOLD_LIMIT_CM` (a run stops
    there), plus ``down_weight`` (default :data:`DOWN_WEIGHT`) times the capped one along down.

    >>> hull_hold_cm(physics.HoldTest({"-y": 3.0, "+y": 0.0, "-x": 0.5, "+x": 0.5, "-z": 0.0, "+z": 0.0}), 1.0)
    2.5
    """
    down_weight = DOWN_WEIGHT if down_weight is None else down_weight
    capped = {d: min(value, physics.HOLD_LIMIT_CM) for d, value in test.displacement_cm.items()}
    return float(np.mean(list(capped.values())) + down_weight * capped["-y"])


def weighed_hold(grasps: list[Grasp], drop_cm: Sequence[float] | None = None,
                 penetration_weight: float = PENETRATION_WEIGHT_CM, no_opposition: float = NO_OPPOSITION_CM,
                 wrench_bonus: float = WRENCH_BONUS_CM) -> np.ndarray:
    """``[K]`` hold score of grasps that :func:`contact_scores` has measured: the drop (cm; each
    grasp's ``sim_displacement_cm`` unless ``drop_cm`` gives another), plus ``penetration_weight``
    times the penetration volume (cm³), plus ``no_opposition`` (cm) where the thumb opposes no
    finger, less ``wrench_bonus`` times the contact wrench quality."""
    drops = [g.scores["sim_displacement_cm"] for g in grasps] if drop_cm is None else drop_cm
    return np.array([moved + penetration_weight * g.scores["penetration_volume_cm3"]
                     + no_opposition * (1.0 - g.scores["thumb_opposition"])
                     - wrench_bonus * g.scores["wrench_quality"] for g, moved in zip(grasps, drops)])


def pose_features(grasps: list[Grasp], posed: list[HandPose]) -> np.ndarray:
    """``[K, 63]`` canonical keypoints in cm of the ``posed`` grasps, left hands mirrored:
    how the diversity metric tells hand poses apart, wherever the hand is on the object."""
    keypoints = np.stack([right_hand_keypoints(p, g.side) for g, p in zip(grasps, posed)])
    return (metrics.canonical_keypoints(keypoints) * metrics.M_TO_CM).reshape(len(grasps), -1)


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


class ObjectDropTest:
    """One object's :class:`~cgen_tool.measure.physics.DropTest`, decomposed when first asked
    for and then shared by every measure of every round and side: V-HACD takes about 3 s on
    pybullet's mug (2.8-3.4 s in three runs), in the main process, and each measure decomposed
    again. Closed with the context (a decomposition never asked for costs nothing)."""

    def __init__(self, obj: ObjectMesh):
        self.obj = obj
        self._test: physics.DropTest | None = None

    def __call__(self) -> physics.DropTest:
        if self._test is None:
            self._test = physics.DropTest(self.obj.vertices, self.obj.faces)
        return self._test

    def __enter__(self) -> "ObjectDropTest":
        return self

    def __exit__(self, *exc) -> None:
        if self._test is not None:
            self._test.close()
            self._test = None


@dataclass
class CandidatePool:
    """The solved candidates of one side for one object, and what the selection measured of
    each: its contact terms (:func:`contact_scores`) and the hold test's stand-in
    (:func:`stand_in_tests`), measured once, when first asked for. Candidates come in rounds
    (``generate`` solves more while too few hold along down: :meth:`holding_down`), and
    :meth:`keep` chooses among all of them. ``drop`` is the object's drop test, which the pools
    of one object share; its context closes it."""

    obj: ObjectMesh
    hand_for: Callable[[str], HandModel]
    drop: ObjectDropTest
    processes: int | None = None
    grasps: list[Grasp] = field(default_factory=list)
    posed: list[HandPose] = field(default_factory=list)
    tests: list[physics.HoldTest] = field(default_factory=list)   # the stand-in's, of the first len(tests)

    def add(self, grasps: list[Grasp]) -> None:
        self.grasps += grasps
        self.posed += [self.hand_for(g.side).skin_grasp(g) for g in grasps]

    def measured(self) -> list[physics.HoldTest]:
        """The stand-in's test of every candidate, measuring those added since the last call."""
        new = slice(len(self.tests), len(self.grasps))
        if self.grasps[new]:
            contact_scores(self.obj, self.grasps[new], self.posed[new], self.hand_for, self.processes)
            self.tests += stand_in_tests(self.obj, self.grasps[new], self.posed[new], self.hand_for, self.processes,
                                         self.drop())
        return self.tests

    def holding_down(self) -> int:
        """How many candidates the stand-in holds along down (the object's -y)."""
        return sum(t.held_down for t in self.measured())

    def keep(self, keep: int, spread_weight: float = SPREAD_WEIGHT_PER_CM) -> list[Grasp]:
        """``keep`` candidates that hold the object well and differ from each other
        (:func:`spread_choice` over :func:`weighed_hold` with the stand-in's :func:`hull_hold_cm`
        for the drop; ``spread_weight`` 0: the best holding alone), in the order they were added, each with its contact terms and the
        papers' -y drop (``sim_displacement_cm``) in its scores; all of them, typed only
        (:func:`score_grasp_types`), when there are no more than ``keep``."""
        if keep >= len(self.grasps):
            return score_grasp_types(self.obj, list(self.grasps), self.posed, self.hand_for)
        scores = weighed_hold(self.grasps, [hull_hold_cm(t) for t in self.measured()])
        chosen = np.sort(spread_choice(scores, pose_features(self.grasps, self.posed), keep, spread_weight))
        kept = [self.grasps[i] for i in chosen]
        drop_scores(self.obj, kept, [self.posed[i] for i in chosen], self.hand_for, self.processes, self.drop())
        return kept


def keep_holding(obj: ObjectMesh, grasps: list[Grasp], keep: int, hand_for: Callable[[str], HandModel],
                 spread_weight: float = SPREAD_WEIGHT_PER_CM) -> list[Grasp]:
    """``keep`` grasps of ``grasps`` that hold ``obj`` well and differ from each other, in their
    original order: :meth:`CandidatePool.keep` of one round."""
    with ObjectDropTest(obj) as drop:
        pool = CandidatePool(obj, hand_for, drop)
        pool.add(grasps)
        return pool.keep(keep, spread_weight)


def _pair_measures(drop: physics.DropTest,
                   pair: tuple[tuple[np.ndarray, np.ndarray], ...]) -> tuple[float, float, float]:
    """(drop-test displacement in cm with both hands static, the hands' shared volume in cm³
    and deepest vertex in mm) of one pair of ``(vertices, faces)`` hands."""
    moved = drop.displacement(*joined_meshes(list(pair)), (physics.DROP_STEPS,), physics.GRAVITY)[0]
    between = metrics.hand_hand_penetration(*pair[0], *pair[1], voxel=RANKING_VOXEL_M)
    return float(moved), between.volume_cm3, between.depth_mm


def pair_hold_scores(obj: ObjectMesh, pairs: list[tuple[Grasp, Grasp]], posed: list[tuple[HandPose, HandPose]],
                     hand_for: Callable[[str], HandModel], processes: int | None = None) -> np.ndarray:
    """``[K]`` hold score of two-hand pairs given both hands ``posed``, lower is better.

    A pair is held when the object stays in the drop test with both hands static; its score
    adds both hands' penetration into the object (cm³, weighed as for one hand), the two
    hands' shared volume (:data:`HAND_HAND_WEIGHT_CM` a cm³) and :data:`NOT_TOUCHING_CM` for a
    hand that does not touch the object. Both hands of a pair get the pair's
    ``sim_displacement_cm``, ``hand_hand_volume_cm3`` and ``hand_hand_depth_mm`` scores, and their
    own ``penetration_volume_cm3``."""
    meshes = [tuple((p.vertices[0].numpy().astype(np.float64), hand_for(g.side).faces.numpy())
                    for g, p in zip(pair, hands)) for pair, hands in zip(pairs, posed)]
    with physics.DropTest(obj.vertices, obj.faces) as drop:
        measured = forked_map(_pair_measures, meshes, drop, processes)
    scores = []
    for pair, hands, (moved, shared, depth) in zip(pairs, meshes, measured):
        total = moved + HAND_HAND_WEIGHT_CM * shared
        for grasp, (v, f) in zip(pair, hands):
            try:
                volume = metrics.penetration_volume(v, f, obj.vertices, obj.faces, voxel=RANKING_VOXEL_M)
            except ValueError:
                volume = 0.0
            grasp.scores.update(sim_displacement_cm=moved, penetration_volume_cm3=float(volume),
                                hand_hand_volume_cm3=shared, hand_hand_depth_mm=depth)
            total += PENETRATION_WEIGHT_CM * volume
            if metrics.contact_distance(v, obj.vertices, obj.faces) > metrics.CONTACT_TOLERANCE_M:
                total += NOT_TOUCHING_CM
        scores.append(total)
    return np.array(scores)


def pair_spread_features(posed: list[tuple[HandPose, HandPose]]) -> np.ndarray:
    """``[K, 126]`` what the spread over pairs tells them apart by: both hands' keypoints and
    where one hand is from the other (:func:`~cgen_tool.measure.metrics.pair_features`)."""
    return metrics.pair_features(*(np.stack([p[k].keypoints[0].numpy() for p in posed]) for k in (0, 1)))


def keep_holding_pairs(obj: ObjectMesh, pairs: list[tuple[Grasp, Grasp]], keep: int,
                       hand_for: Callable[[str], HandModel], spread_weight: float = PAIR_SPREAD_WEIGHT_PER_CM,
                       processes: int | None = None) -> list[tuple[Grasp, Grasp]]:
    """``keep`` two-hand pairs that hold ``obj`` (:func:`pair_hold_scores`) and differ
    (:func:`spread_choice` over :func:`pair_spread_features`), in their original order; both
    hands of a kept pair carry its hold scores and their own grasp type."""
    posed = [tuple(hand_for(g.side).skin_grasp(g) for g in pair) for pair in pairs]
    scores = pair_hold_scores(obj, pairs, posed, hand_for, processes)
    chosen = np.arange(len(pairs))
    if keep < len(pairs):
        chosen = np.sort(spread_choice(scores, pair_spread_features(posed), keep, spread_weight))
    for i in chosen:
        score_grasp_types(obj, list(pairs[i]), list(posed[i]), hand_for)
    return [pairs[i] for i in chosen]


def rescore(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel]) -> list[Grasp]:
    """Every score a kept grasp carries (drop test, penetration, grasp type) measured again:
    for grasps changed after their selection, such as an artist's edit."""
    hold_scores(obj, grasps, [hand_for(g.side).skin_grasp(g) for g in grasps], hand_for)
    return grasps


def score_grasp_types(obj: ObjectMesh, grasps: list[Grasp], posed: list[HandPose],
                      hand_for: Callable[[str], HandModel]) -> list[Grasp]:
    """Each grasp's type (:func:`cgen_tool.measure.metrics.grasp_type`) into its scores, 0 or 1
    but ``fingers_in_contact`` (0 to 4): what grasps.json reports beside the drop test.
    ``posed``: each grasp's skinned hand, as the selection made it."""
    for grasp, pose in zip(grasps, posed):
        hand = hand_for(grasp.side)
        grasp.scores.update(_type_scores(metrics.grasp_type(pose.vertices[0].numpy(), hand.part_labels.numpy(),
                                                            pose.keypoints[0].numpy(), obj.vertices, obj.faces)))
    return grasps


def _type_scores(kind: metrics.GraspType) -> dict[str, float]:
    return {"thumb_opposition": float(kind.thumb_opposition), "fingers_in_contact": float(kind.fingers_in_contact),
            "palm_contact": float(kind.palm_contact), "open_palm": float(kind.open_palm)}


def score_holds(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                processes: int | None = None) -> list[Grasp]:
    """The six-direction hold test (:func:`physics.hold_test`, 1 s of gravity along each of
    ±x, ±y, ±z; -y is the object's down) of each sample, a pair's two hands together, into
    its grasps' scores: ``hold_directions`` (0 to 6 held) and ``held_down`` (0 or 1). About
    2-6 s a sample on one core, so for the kept grasps only (``generate --hold-test``), never
    for ranking candidates."""
    def mesh(grasp: Grasp) -> tuple[np.ndarray, np.ndarray]:
        hand = hand_for(grasp.side)
        return hand.skin_grasp(grasp).vertices[0].numpy().astype(np.float64), hand.faces.numpy()

    groups = sample_groups(grasps)
    bodies = [(*joined_meshes([mesh(grasps[i]) for i in group]),
               physics.joined_parts([hand_for(grasps[i].side).part_labels.numpy() for i in group]))
              for group in groups]
    with physics.DropTest(obj.vertices, obj.faces) as drop:
        tests = forked_map(_held, bodies, drop, processes)
    for group, test in zip(groups, tests):
        for i in group:
            grasps[i].scores.update(hold_directions=float(test.directions_held), held_down=float(test.held_down))
    return grasps


def _held(drop: physics.DropTest, hand: tuple[np.ndarray, np.ndarray, np.ndarray]) -> physics.HoldTest:
    return physics.hold_test(drop, *hand)


def holds_region(obj: ObjectMesh, grasp: Grasp, hand: HandModel, region: Region) -> bool:
    """The grasp holds the object by the region: the thumb and at least
    :data:`~cgen_tool.generation.region.FINGERS_IN_REGION` fingers touch it inside."""
    posed = hand.skin_grasp(grasp).vertices[0].numpy()
    contacts = metrics.digit_contacts(posed, hand.part_labels.numpy(), obj.vertices, obj.faces)
    inside = {d for d, (points, _) in contacts.items() if region.contains(points).any()}
    return "thumb" in inside and len(inside - {"thumb", "palm"}) >= FINGERS_IN_REGION
