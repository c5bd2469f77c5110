"""Keeping the generated grasps that hold: the ranking (the drop test itself: test_metrics)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

from cgen_tool.generation import selection
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel


@pytest.fixture(scope="module")
def hands() -> dict[str, HandModel]:
    return {"right": HandModel.builtin("right")}


def box() -> ObjectMesh:
    mesh = trimesh.creation.box((0.04, 0.04, 0.04))
    return ObjectMesh("box", np.asarray(mesh.vertices), np.asarray(mesh.faces))


def hand_centred_at(hands, centre) -> Grasp:
    """The rest hand translated so that the mean of its vertices lies at ``centre``."""
    hand = hands["right"]
    mean = hand.skin(hand.zero_pose(1), hand.default_shape(1)).vertices[0].numpy().mean(0)
    return Grasp("right", np.zeros(48), hand.default_shape()[0].numpy().astype(np.float64),
                 np.asarray(centre, np.float64) - mean)


class FakeDrop:
    """Displacement along gravity = |mean coordinate of the hand along gravity's axis| in cm
    (the -y drop: |mean y|), 0 along z, where the hands stand off out of the box's way: a
    stand-in with known answers. The hold test's stand-in reads it through the six directions:
    a hand at (0, y, z) moves the object y cm along ±y, none along ±x and ±z, so its score
    (:func:`selection.hull_hold_cm`) is 2 y / 6 + DOWN_WEIGHT y below the 2 cm cap."""

    made = 0   # decompositions so far

    def __init__(self, vertices, faces):
        FakeDrop.made += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        pass

    def displacement(self, hand_vertices, hand_faces, steps, gravity):
        return self.displacements(hand_vertices, hand_faces, [gravity], steps)[0]

    def displacements(self, hand_vertices, hand_faces, gravities, steps, **engine):
        axes = [int(np.argmax(np.abs(g))) for g in gravities]
        return [[0.0 if axis == 2 else abs(float(np.mean(hand_vertices[:, axis]))) * 100.0] for axis in axes]


def test_the_best_holding_grasps_are_kept_in_their_order(monkeypatch, hands):
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)
    far = 0.5   # metres along z: no overlap with the box
    grasps = [hand_centred_at(hands, [0.0, y, far]) for y in (0.019, 0.001, 0.010, 0.005)]   # 1.9, 0.1, 1, 0.5 cm
    kept = selection.keep_holding(box(), grasps, 2, hands.get, spread_weight=0.0)
    assert kept == [grasps[1], grasps[3]]
    # only the kept are dropped as the papers drop them; every candidate is measured and typed
    np.testing.assert_allclose([g.scores["sim_displacement_cm"] for g in kept], [0.1, 0.5], atol=1e-4)
    assert ["sim_displacement_cm" in g.scores for g in grasps] == [False, True, False, True]
    assert [g.scores["penetration_volume_cm3"] for g in grasps] == [0.0] * 4   # far from the box
    assert [g.scores["thumb_opposition"] for g in grasps] == [0.0] * 4         # none touches
    assert selection.keep_holding(box(), grasps, 5, hands.get) == grasps              # nothing to choose


def test_the_drop_tests_in_forked_workers_give_each_hand_its_own_answer(monkeypatch, hands):
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)   # forked workers inherit the stand-in
    grasps = [hand_centred_at(hands, [0.0, y, 0.5]) for y in (0.10, 0.01, 0.05, 0.02, 0.03)]
    posed = [hands[g.side].skin_grasp(g) for g in grasps]
    serial = selection.hold_scores(box(), grasps, posed, hands.get, processes=1)
    np.testing.assert_allclose(serial, np.array([10, 1, 5, 2, 3]) + selection.NO_OPPOSITION_CM, atol=1e-4)  # none opposes
    np.testing.assert_array_equal(selection.hold_scores(box(), grasps, posed, hands.get, processes=2), serial)


def test_holding_by_penetrating_loses_to_holding_less(monkeypatch, hands):
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)
    through = hand_centred_at(hands, [0.0, 0.0, 0.0])       # "holds" perfectly, through the box
    beside = hand_centred_at(hands, [0.0, 0.005, 0.5])      # moves 0.5 cm, touches nothing
    kept = selection.keep_holding(box(), [through, beside], 1, hands.get, spread_weight=0.0)
    volume = through.scores["penetration_volume_cm3"]
    beside_cm = 2 * 0.5 / 6 + selection.DOWN_WEIGHT * 0.5
    assert beside_cm / selection.PENETRATION_WEIGHT_CM < volume < 64.0   # worth more than the drop, less than the box
    assert kept == [beside]


def test_a_hand_whose_thumb_opposes_no_finger_pays_and_contacts_that_resist_every_way_earn():
    def measured(moved_cm: float, opposed: bool, quality: float = 0.0) -> Grasp:
        return Grasp("right", np.zeros(48), np.zeros(10), np.zeros(3), scores={
            "sim_displacement_cm": moved_cm, "penetration_volume_cm3": 0.5, "thumb_opposition": float(opposed),
            "wrench_quality": quality})

    palm_under, pinch = measured(1.0, opposed=False), measured(2.5, opposed=True)
    scores = selection.weighed_hold([palm_under, pinch])
    np.testing.assert_allclose(scores, [1.0 + 0.5 * selection.PENETRATION_WEIGHT_CM + selection.NO_OPPOSITION_CM,
                                        2.5 + 0.5 * selection.PENETRATION_WEIGHT_CM])
    assert scores[1] < scores[0]                                      # the pinch that drops further is kept first
    assert list(selection.weighed_hold([palm_under, pinch], no_opposition=0.0).argsort()) == [0, 1]
    # a pinch whose contacts close the wrench space beats one that drops less
    closing = measured(2.0, opposed=True, quality=0.1)
    scores = selection.weighed_hold([pinch, closing], drop_cm=[1.5, 2.0])   # drops given: the six-drop stage
    np.testing.assert_allclose(scores[1] - scores[0], 0.5 - 0.1 * selection.WRENCH_BONUS_CM)
    assert scores[1] < scores[0]


def test_candidates_are_ranked_by_the_hold_tests_stand_in_over_six_directions(monkeypatch, hands):
    """The fake moves a hand by its mean coordinate along gravity's axis. The stand-in's score is
    the mean over six directions, each capped at the 2 cm hold limit, plus DOWN_WEIGHT times the
    capped -y: ``down_only`` drops least along -y (1 cm) but 8 cm sideways, which counts as 2, so
    it scores 1.0 + 2 x 1.0 = 3.0; ``level`` (1.05 cm along y, 1 along x) scores 0.68 + 2.1 =
    2.78 and is kept; ``falls`` (3 cm along y) scores 0.67 + 4."""
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)
    monkeypatch.setattr(selection, "DOWN_WEIGHT", 2.0)
    down_only = hand_centred_at(hands, [0.08, 0.01, 0.5])
    level = hand_centred_at(hands, [0.01, 0.0105, 0.5])
    falls = hand_centred_at(hands, [0.0, 0.03, 0.5])
    grasps = [down_only, level, falls]
    assert selection.keep_holding(box(), grasps, 1, hands.get, spread_weight=0.0) == [level]
    np.testing.assert_allclose(level.scores["sim_displacement_cm"], 1.05, atol=1e-4)   # the -y drop, reported
    posed = [hands[g.side].skin_grasp(g) for g in grasps]
    tests = selection.stand_in_tests(box(), grasps, posed, hands.get, processes=1)
    np.testing.assert_allclose(selection.weighed_hold(grasps, [selection.hull_hold_cm(t) for t in tests]),
                               np.array([3.0, 4.1 / 6 + 2.1, 4 / 6 + 4.0]) + selection.NO_OPPOSITION_CM, atol=1e-3)


def test_a_pool_grows_by_rounds_and_measures_each_candidate_once(monkeypatch, hands):
    """Rounds add candidates; the stand-in runs on each once; the choice is over all of them;
    the object is decomposed once for all of it."""
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)
    monkeypatch.setattr(FakeDrop, "made", 0)
    tested, real = [], selection.stand_in_tests

    def counted(obj, grasps, *args, **kwargs):
        tested.append(len(grasps))
        return real(obj, grasps, *args, **kwargs)

    monkeypatch.setattr(selection, "stand_in_tests", counted)
    with selection.ObjectDropTest(box()) as drop:
        pool = selection.CandidatePool(box(), hands.get, drop, processes=1)
        first = [hand_centred_at(hands, [0.0, y, 0.5]) for y in (0.03, 0.005)]      # falls (3 cm), holds
        pool.add(first)
        assert FakeDrop.made == 0                                                   # not until measured
        assert pool.holding_down() == 1
        later = [hand_centred_at(hands, [0.0, y, 0.5]) for y in (0.001, 0.025)]     # holds best, falls
        pool.add(later)
        assert pool.holding_down() == 2 and tested == [2, 2]
        assert pool.keep(2, spread_weight=0.0) == [first[1], later[0]] and tested == [2, 2]
    assert FakeDrop.made == 1


def flexed(grasp: Grasp, degrees: float) -> Grasp:
    """``grasp`` with every finger joint bent by ``degrees`` about its local z axis."""
    pose = grasp.pose.copy()
    pose[3:].reshape(15, 3)[:, 2] = np.radians(degrees)
    return Grasp(grasp.side, pose, grasp.shape, grasp.trans)


def test_a_different_hand_beats_a_near_copy_of_a_kept_one(monkeypatch, hands):
    monkeypatch.setattr(selection.physics, "DropTest", FakeDrop)
    far = 0.5
    best, copy = (hand_centred_at(hands, [0.0, y, far]) for y in (0.010, 0.011))    # 1.0 and 1.1 cm
    other = flexed(hand_centred_at(hands, [0.0, 0.015, far]), 40.0)                  # about 1.5 cm
    features = selection.pose_features([best, copy, other], [hands[g.side].skin_grasp(g) for g in (best, copy, other)])
    apart = float(np.linalg.norm(features[2] - features[0]))
    assert float(np.linalg.norm(features[1] - features[0])) < 1e-6 < 2.0 < apart  # same pose; a bent one, cm apart
    assert selection.keep_holding(box(), [best, copy, other], 2, hands.get, spread_weight=0.0) == [best, copy]
    assert selection.keep_holding(box(), [best, copy, other], 2, hands.get, spread_weight=0.3) == [best, other]
    # a small weight does not buy a much worse hold
    assert selection.keep_holding(box(), [best, copy, other], 2, hands.get, spread_weight=0.01) == [best, copy]


def test_the_spread_choice_is_greedy_on_score_less_distance():
    scores = np.array([1.0, 1.0, 2.0, 0.5])
    features = np.array([[0.0], [0.1], [10.0], [0.0]])
    assert list(selection.spread_choice(scores, features, 2, 0.0)) == [3, 0]
    assert list(selection.spread_choice(scores, features, 2, 0.5)) == [3, 2]       # 2 - 5 beats 1 - 0.05
    assert list(selection.spread_choice(scores, features, 3, 0.5)) == [3, 2, 1]


class PlateHand:
    """A 10 x 10 cm plate, 4 mm thick, standing in for a hand: ``skin_grasp`` puts its centre
    at the grasp's translation (pybullet, which the hold test runs, is real)."""

    def __init__(self):
        self.plate = trimesh.creation.box((0.1, 0.004, 0.1))
        self.faces = torch.as_tensor(np.asarray(self.plate.faces))
        self.part_labels = torch.zeros(len(self.plate.vertices), dtype=torch.long)   # one part: one body

    def skin_grasp(self, grasp: Grasp) -> SimpleNamespace:
        return SimpleNamespace(vertices=torch.as_tensor(np.asarray(self.plate.vertices) + grasp.trans)[None])


def test_the_hold_test_scores_a_pair_with_both_hands_together():
    """A 3 cm cube between a plate under it and one over it: alone, each holds it only where
    gravity presses the cube onto it (-y, +y); the two as one pair clamp it, held every way."""
    cube = trimesh.creation.box((0.03, 0.03, 0.03))
    obj = ObjectMesh("cube", np.asarray(cube.vertices), np.asarray(cube.faces))
    plates = PlateHand()

    def under_and_over(pair: bool) -> list[Grasp]:
        return [Grasp(side, np.zeros(48), np.zeros(10), np.array([0.0, y, 0.0]), sample=0 if pair else k)
                for k, (side, y) in enumerate((("right", -0.017), ("left", 0.017)))]

    apart = selection.score_holds(obj, under_and_over(pair=False), lambda side: plates, processes=2)
    assert [(g.scores["hold_directions"], g.scores["held_down"]) for g in apart] == [(1.0, 1.0), (1.0, 0.0)]
    together = selection.score_holds(obj, under_and_over(pair=True), lambda side: plates)
    assert [(g.scores["hold_directions"], g.scores["held_down"]) for g in together] == [(6.0, 1.0), (6.0, 1.0)]
