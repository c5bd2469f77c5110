"""`cgen-tool eval` on a small results folder with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from cli_run import assert_one_line_error, run_cli

from cgen_tool.evaluation import report as evaluation
from cgen_tool.measure import metrics
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel, right_hand_keypoints
from cgen_tool.hand.presets import load_pose
from exporters.mesh import write_mesh
from exporters.params import write_params


def box_under_the_palm() -> tuple[ObjectMesh, Grasp, Grasp]:
    """A box pressed 2 mm into the palm from below; the grasp touching it, and the hand 20 cm away."""
    hand = HandModel.builtin("right")
    pose = load_pose("relaxed", hand)
    verts = hand.skin(pose).vertices[0].numpy()
    palm = verts[hand.part_labels.numpy() == 0]
    box = trimesh.creation.box([0.06, 0.04, 0.06])
    box.apply_translation([palm[:, 0].mean(), palm[:, 1].min() - 0.02 + 0.002, palm[:, 2].mean()])
    touching = Grasp("right", pose[0].numpy().astype(np.float64), hand.default_shape()[0].numpy(), np.zeros(3))
    away = Grasp("right", touching.pose, touching.shape, np.array([0.0, 0.2, 0.0]))
    return ObjectMesh("box", np.asarray(box.vertices), np.asarray(box.faces)), touching, away


def test_eval_reports_contact_and_falling(monkeypatch, capsys, tmp_path):
    box, touching, away = box_under_the_palm()
    for name, grasp in (("touching", touching), ("away", away)):
        folder = tmp_path / "results" / name
        folder.mkdir(parents=True)
        write_mesh(folder / "object.obj", box.vertices, box.faces)
        write_params(folder / "grasps.json", [grasp, grasp])

    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    tmp_path = tmp_path / "results"
    code, out, err = run_cli(monkeypatch, capsys, "eval", str(tmp_path))
    assert code == 0, err
    assert "touching" in out and "overall" in out
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["touching"]["contact"] == 1.0 and summary["away"]["contact"] == 0.0
    assert 0.0 < summary["touching"]["penetration_volume"] < 3.0
    assert summary["away"]["penetration_volume"] == 0.0
    # nothing holds the far box: it falls freely, about g t²/2 = 10.4 cm in 35 steps
    assert 8.0 < summary["away"]["simulation_displacement"] < 12.0
    assert summary["overall"]["contact"] == 0.5
    # four grasps in all, too few to fill HALO's 20 clusters: no diversity figure, pooled or not
    assert "entropy_pooled" not in summary["overall"] and "entropy" not in summary["touching"]
    assert "all grasps pooled" not in out


@pytest.mark.parametrize("change, needle", [
    ({"hand": "mano"}, "grasp 1: posed for the mano hand, not the builtin one used here"),
    ({"shape": np.zeros(10)}, "grasp 1: shape must have 6 values, got 10"),
])
def test_eval_refuses_grasps_of_another_hand(monkeypatch, capsys, tmp_path, change, needle):
    """MANO's ten betas read as the built-in hand's six phenotypes would measure the wrong hand."""
    box, touching, _ = box_under_the_palm()
    folder = tmp_path / "results" / "box"
    folder.mkdir(parents=True)
    write_mesh(folder / "object.obj", box.vertices, box.faces)
    other = Grasp(**{**vars(touching), **change})
    write_params(folder / "grasps.json", [touching, other])
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    code, _, err = run_cli(monkeypatch, capsys, "eval", str(tmp_path / "results"))
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "results" / "eval.json").exists()


def test_evaluation_in_two_processes_and_from_the_cache_gives_the_same_figures(monkeypatch, tmp_path):
    box, touching, away = box_under_the_palm()
    # the first object takes longest, so a pool that handed results on as they finish would reorder them
    items = [("slow", box, [touching] * 6), ("empty", box, []), ("quick", box, [away])]
    fresh = evaluation.evaluate_objects(items)
    assert list(fresh) == ["slow", "quick", "overall"]
    cache = tmp_path / "cache"
    parallel = evaluation.evaluate_objects(items, workers=2, cache=cache)
    assert list(parallel) == list(fresh)
    for name in fresh:
        assert parallel[name] == pytest.approx(fresh[name])
    stored = sorted(cache.glob("*.npz"))
    assert len(stored) == 2

    measured = []
    real = evaluation.evaluate_grasps
    monkeypatch.setattr(evaluation, "evaluate_grasps", lambda obj, grasps, *a: measured.append(grasps) or real(obj, grasps, *a))
    again = evaluation.evaluate_objects(items, cache=cache)
    assert measured == []                                      # all of it read back
    for name in fresh:
        assert again[name] == pytest.approx(fresh[name])
    nearer = Grasp("right", away.pose, away.shape, away.trans * 0.5)
    evaluation.evaluate_objects([items[0], ("quick", box, [nearer])], cache=cache)
    assert len(measured) == 1 and measured[0][0] is nearer     # only the changed object measured again


def test_a_corrupt_or_unwritable_evaluation_cache_is_passed_over(monkeypatch, tmp_path):
    box, touching, away = box_under_the_palm()
    items = [("touching", box, [touching]), ("away", box, [away])]
    cache = tmp_path / "cache"
    fresh = evaluation.evaluate_objects(items, simulate=False, cache=cache)
    for path in cache.glob("*.npz"):
        path.write_bytes(b"not a zip file")
    again = evaluation.evaluate_objects(items, simulate=False, cache=cache)
    assert again["overall"] == pytest.approx(fresh["overall"])
    assert all(evaluation._read_result(path) is not None for path in cache.glob("*.npz"))   # measured and stored again
    blocker = tmp_path / "a file"
    blocker.write_text("")
    beside = evaluation.evaluate_objects(items, simulate=False, cache=blocker / "cache")
    assert beside["overall"] == pytest.approx(fresh["overall"])


def test_diversity_is_given_only_for_more_grasps_than_clusters():
    """With 20 grasps or fewer every grasp fills a cluster of its own, so the entropy would be
    ln N and the cluster size 0 whatever the grasps: such an object shows '-', and the pooled
    figures come from all 50 grasps."""
    box, touching, _ = box_under_the_palm()
    rng = np.random.default_rng(0)

    def varied(n: int) -> list[Grasp]:
        return [Grasp("right", touching.pose + rng.normal(0, 0.15, touching.pose.shape), touching.shape,
                      touching.trans) for _ in range(n)]

    summary = evaluation.evaluate_objects([("few", box, varied(metrics.DIVERSITY_CLUSTERS)),
                                           ("many", box, varied(metrics.DIVERSITY_CLUSTERS + 10))], simulate=False)
    few, many, overall = summary["few"], summary["many"], summary["overall"]
    assert "entropy" not in few and "cluster_size" not in few
    assert 0.0 < many["entropy"] < math.log(metrics.DIVERSITY_CLUSTERS) and many["cluster_size"] > 0.1
    assert overall["entropy"] == pytest.approx(many["entropy"])   # the mean of the objects that have one
    assert 0.0 < overall["entropy_pooled"] < math.log(metrics.DIVERSITY_CLUSTERS)
    assert overall["entropy_pooled"] != pytest.approx(many["entropy"])   # the few are pooled too
    assert overall["cluster_size_pooled"] > 0.1

    few_row = next(line for line in evaluation.markdown_table(summary) if line.startswith("| few |"))
    assert few_row.endswith("| - | - |")
    table = evaluation.format_table(summary).splitlines()
    assert table[1].split()[-2:] == ["-", "-"]
    assert table[-1].startswith(f"all grasps pooled: entropy {overall['entropy_pooled']:.3f}")


def test_a_left_hand_is_compared_as_the_right_hand_it_mirrors():
    from cgen_tool.core.hand_layout import MIRROR, mirror_pose

    right = HandModel.builtin("right")
    rng = np.random.default_rng(0)
    pose = np.concatenate([rng.normal(0, 0.5, 3), rng.uniform(0, 0.6, 45)])
    trans = np.array([0.03, -0.02, 0.05])
    as_right = Grasp("right", pose, right.default_shape()[0].numpy().astype(np.float64), trans)
    as_left = Grasp("left", mirror_pose(pose), as_right.shape, trans @ MIRROR)
    left = right.mirrored()
    kept = right_hand_keypoints(right.skin_grasp(as_right), "right")
    mirrored = right_hand_keypoints(left.skin_grasp(as_left), "left")
    raw_left = left.skin_grasp(as_left).keypoints[0].numpy()
    np.testing.assert_allclose(mirrored, kept, atol=1e-5)
    assert np.abs(raw_left - kept).max() > 0.01     # unmirrored, the two differ by centimetres


def test_eval_hold_reports_the_six_directions_and_the_grasp_type(monkeypatch, capsys, tmp_path):
    """A box under the relaxed hand's palm: resting on it, it is held only when gravity pushes
    it up into the palm; the far box is held nowhere. The grasp type flags the palm contact."""
    box, touching, away = box_under_the_palm()
    for name, grasp in (("touching", touching), ("away", away)):
        folder = tmp_path / "results" / name
        folder.mkdir(parents=True)
        write_mesh(folder / "object.obj", box.vertices, box.faces)
        write_params(folder / "grasps.json", [grasp])
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    code, out, err = run_cli(monkeypatch, capsys, "eval", str(tmp_path / "results"), "--hold", "--no-simulate")
    assert code == 0, err
    assert "held 6" in out and "open palm" in out
    summary = json.loads((tmp_path / "results" / "eval.json").read_text())
    touching_row, away_row = summary["touching"], summary["away"]
    assert touching_row["palm_contact"] == 1.0 and touching_row["thumb_opposition"] == 0.0
    assert touching_row["held_down"] == 0.0 and touching_row["held_all_six"] == 0.0
    assert 1.0 <= touching_row["hold_directions"] <= 2.0            # pushed up into the palm it stays
    assert away_row["hold_directions"] == 0.0 and away_row["palm_contact"] == 0.0
    assert summary["overall"]["held_three"] == 0.0 and "simulation_displacement" not in touching_row


def test_eval_measures_two_hand_pairs_as_pairs(monkeypatch, capsys, tmp_path):
    """A folder of (right, left) pairs gets the pair figures: each hand's penetration and
    contact, the hands' shared volume; the same grasps unpaired are one-hand grasps, and
    the cache keeps the two apart."""
    box, touching, away = box_under_the_palm()
    right = Grasp("right", touching.pose, touching.shape, touching.trans, sample=0)
    left = Grasp("left", away.pose, away.shape, away.trans, sample=0)       # 20 cm above: touches nothing
    folder = tmp_path / "results" / "pair"
    folder.mkdir(parents=True)
    write_mesh(folder / "object.obj", box.vertices, box.faces)
    write_params(folder / "grasps.json", [right, left])
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    code, out, err = run_cli(monkeypatch, capsys, "eval", str(tmp_path / "results"), "--hold")
    assert code == 0, err
    assert "RL cm³" in out and "R pen cm³" in out
    row = json.loads((tmp_path / "results" / "eval.json").read_text())["pair"]
    alone = evaluation.evaluate_grasps(box, [touching], evaluation.hands_by_side(HandModel.builtin("right")))
    assert row["penetration_volume_right"] == pytest.approx(alone["penetration_volume"][0], rel=1e-6)
    assert row["penetration_volume_right"] > 0.0
    assert row["penetration_volume_left"] == 0.0 and row["hand_hand_volume"] == 0.0
    assert row["contact_right"] == 1.0 and row["contact_left"] == 0.0 and row["hand_hand_depth_2mm"] == 1.0
    assert 0.0 <= row["hold_directions"] <= 6.0 and "simulation_displacement" in row and "contact" not in row
    unpaired = [Grasp(g.side, g.pose, g.shape, g.trans) for g in (right, left)]
    single = evaluation.evaluate_objects([("pair", box, unpaired)], simulate=False, cache=tmp_path / "cache2")
    paired = evaluation.evaluate_objects([("pair", box, [right, left])], simulate=False, cache=tmp_path / "cache2")
    assert single["pair"]["contact_2mm"] == 0.5 and "hand_hand_volume" not in single["pair"]
    assert paired["pair"]["hand_hand_volume"] == 0.0 and "contact_2mm" not in paired["pair"]
