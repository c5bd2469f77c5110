"""Keeping the generated grasps that hold: the ranking (the drop test itself: test_metrics)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cgen_tool import selection
from cgen_tool.grasp import Grasp, ObjectMesh
from cgen_tool.hand_model import HandModel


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
    """Displacement = |mean y of the hand| in cm: a stand-in with known answers."""

    def __init__(self, vertices, faces):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def displacement(self, hand_vertices, hand_faces, steps, gravity):
        return [abs(float(np.mean(hand_vertices[:, 1]))) * 100.0]


def test_the_best_holding_grasps_are_kept_in_their_order(monkeypatch, hands):
    monkeypatch.setattr(selection.metrics, "DropTest", FakeDrop)
    far = 0.5   # metres along z: no overlap with the box
    grasps = [hand_centred_at(hands, [0.0, y, far]) for y in (0.10, 0.01, 0.05, 0.02)]   # 10, 1, 5, 2 cm
    kept = selection.keep_holding(box(), grasps, 2, hands.get)
    assert kept == [grasps[1], grasps[3]]
    np.testing.assert_allclose([g.scores["sim_displacement_cm"] for g in grasps], [10, 1, 5, 2], atol=1e-4)
    # the volume is measured only while it can change the choice: not for the 5 and 10 cm ones
    assert [g.scores.get("penetration_volume_cm3") for g in grasps] == [None, 0.0, None, 0.0]
    assert selection.keep_holding(box(), grasps, 5, hands.get) == grasps              # nothing to choose


def test_holding_by_penetrating_loses_to_holding_less(monkeypatch, hands):
    monkeypatch.setattr(selection.metrics, "DropTest", FakeDrop)
    through = hand_centred_at(hands, [0.0, 0.0, 0.0])       # "holds" perfectly, through the box
    beside = hand_centred_at(hands, [0.0, 0.01, 0.5])       # moves 1 cm, touches nothing
    kept = selection.keep_holding(box(), [through, beside], 1, hands.get)
    volume = through.scores["penetration_volume_cm3"]
    assert 1.0 / selection.PENETRATION_WEIGHT_CM < volume < 64.0     # more than 1 cm's worth, less than the box
    assert kept == [beside]
