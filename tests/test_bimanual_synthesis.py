"""Two-hand training data: the two-hand objects, pair templates and layouts, a pair closed
on a box and checked as the filters promise, and the dataset writer with its checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.measure import metrics, physics
from cgen_tool.objects import library as lib
from cgen_tool.synth import runner
from cgen_tool.synth import store as dataset
from cgen_tool.synth.bimanual import (UP, PairLayout, PairSynthesiser, hand_templates, load_pair_template,
                                      load_pair_templates, pair_template_names)
from cgen_tool.synth.synthesiser import SynthesisConfig, Synthesiser

FAST = {"batch": 16, "max_rounds": 1, "refine_steps": 50, "push_steps": 12, "sweep_steps": 14,
        "penetration_volume": False}


def crate() -> ObjectMesh:
    """A 30 x 24 x 26 cm box: carried between two palms."""
    mesh = trimesh.creation.box((0.30, 0.24, 0.26))
    return ObjectMesh("crate", mesh.vertices, mesh.faces.copy())


# ------------------------------------------------------------------------------ the objects

def test_two_hand_splits_are_large_disjoint_and_leave_the_one_hand_splits_alone():
    two, val = lib.library("two"), lib.library("two_val")
    assert len(two) >= 500 and not {s.name for s in two} & {s.name for s in val}
    assert {s.family for s in two} == set(lib.TWO_HAND_SCALED) | set(lib.TWO_HAND_FAMILIES)
    assert not any(s.family in lib.TWO_HAND_FAMILIES for s in lib.library("train") + lib.library("val"))
    for spec in (two[0], next(s for s in val if s.family == "bar")):
        mesh = lib.build_object(spec)
        lo, hi = lib.TWO_HAND_EXTENT_OF.get(spec.family, lib.TWO_HAND_EXTENT_M)
        assert lo <= np.ptp(mesh.vertices, axis=0).max() <= hi
        assert dataset.build_mesh({"name": spec.name, "kind": "library"}).vertices.shape == mesh.vertices.shape


@pytest.mark.parametrize("family", sorted(lib.TWO_HAND_FAMILIES))
def test_two_hand_shapes_are_closed_and_the_seed_changes_them(family):
    meshes = [lib.make_object(family, seed) for seed in (0, 1)]
    for mesh in meshes:
        assert trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight
    assert not np.allclose(np.ptp(meshes[0].vertices, 0), np.ptp(meshes[1].vertices, 0))


def test_every_pair_template_reads_and_names_hand_templates_that_exist():
    hand = HandModel.builtin("right")
    pairs = load_pair_templates()
    assert {p.name for p in pairs} == set(pair_template_names()) and len(pairs) >= 4
    assert {t.name for t in hand_templates(pairs, hand)} >= {p.right for p in pairs} | {p.left for p in pairs}


def test_a_bad_pair_template_is_refused_in_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"right": "medium_wrap", "left": "medium_wrap", "layout": "juggle", "object_size_cm": [20, 60]}')
    with pytest.raises(CgenError, match="bad.*'layout' must be one of sides, ends, cap, under"):
        load_pair_template(bad)
    with pytest.raises(CgenError, match="unknown pair template 'nope'.*palms_sides"):
        load_pair_template("nope")


# ------------------------------------------------------------------------------ the layouts

def test_layouts_put_the_right_hand_on_the_right_and_the_left_on_the_left():
    mesh = trimesh.creation.box((0.4, 0.3, 0.3))
    points, faces = trimesh.sample.sample_surface_even(mesh, 4000, seed=0)
    normals = mesh.face_normals[faces]
    rng = np.random.default_rng(0)
    for kind in ("sides", "under", "cap"):
        layout = PairLayout.draw(kind, points, rng)
        right, left = layout.masks(points, normals)
        assert right.any() and left.any() and not (right & left).any()
        assert np.allclose(layout.right, np.cross(layout.facing, UP)) and abs(layout.facing @ UP) < 1e-12
        if kind == "cap":
            assert (points[left] @ UP).min() > (points[right] @ UP).max()       # the cap above the body
        else:
            assert (points[right] @ layout.right).min() > 0 > (points[left] @ layout.right).max()
        if kind == "under":
            assert (normals[right | left] @ UP).max() < -0.6                   # both from below
    pole = trimesh.creation.cylinder(radius=0.02, height=0.5)                 # upright: too narrow to carry
    pole.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))   # between two palms
    pole_points, pole_faces = trimesh.sample.sample_surface_even(pole, 2000, seed=0)
    assert not any(m.any() for m in PairLayout.draw("sides", pole_points, rng).masks(pole_points,
                                                                                      pole.face_normals[pole_faces]))
    bottle = lib.make_object("bottle", 0)
    assert PairLayout.suits("cap", bottle.vertices) and not PairLayout.suits("cap", points)   # a box has no cap
    bar = trimesh.creation.box((0.5, 0.03, 0.03))                              # lying along x
    points, faces = trimesh.sample.sample_surface_even(bar, 4000, seed=0)
    layout = PairLayout.draw("ends", points, rng)
    right, left = layout.masks(points, bar.face_normals[faces])
    assert abs(layout.facing[0]) < 0.01                                       # faced square on
    assert points[right, 0].min() * np.sign(layout.right[0]) > 0.07            # the right hand's end ...
    assert points[left, 0].max() * np.sign(layout.right[0]) < -0.07            # ... and the left's


# ------------------------------------------------------------------------------ a pair

@pytest.fixture(scope="module")
def pairs_on_crate(one_thread):
    templates = load_pair_templates(["palms_sides"])
    hand = HandModel.builtin("right")
    synth = Synthesiser(hand, hand_templates(templates, hand), SynthesisConfig(**FAST))
    maker = PairSynthesiser(templates, synth=synth)
    return maker, maker.synthesise(crate(), 2, seed=0)


def test_a_pair_holds_the_crate_between_two_palms_without_touching_itself(pairs_on_crate):
    maker, pairs = pairs_on_crate
    assert pairs, "no pair accepted on the crate"
    obj = crate()
    hands = {"right": HandModel.builtin("right"), "left": HandModel.builtin("left")}
    for right, left, name, scores in pairs:
        assert (right.side, left.side, name) == ("right", "left", "palms_sides")
        posed = {}
        for g in (right, left):
            with torch.no_grad():
                posed[g.side] = hands[g.side].skin_grasp(g).vertices[0].double().numpy()
            d = metrics.signed_distances(posed[g.side], obj.vertices, obj.faces)  # < 0 inside
            assert -0.0035 < d.min() < 0.002                                   # on the box, not through it
        # the right hand on one side face and the left on the opposite one, palms facing in
        side_r, side_l = posed["right"].mean(0), posed["left"].mean(0)
        assert np.linalg.norm(side_r - side_l) > 0.2
        between = metrics.hand_hand_penetration(posed["right"], hands["right"].faces.numpy(),
                                                posed["left"], hands["left"].faces.numpy())
        assert between.depth_mm <= 2.0 and between.gap_mm > 0.1
        np.testing.assert_allclose(scores["hand_hand_depth_mm"], between.depth_mm, atol=1e-6)
        both = np.concatenate([posed["right"], posed["left"]])
        faces = np.concatenate([hands["right"].faces.numpy(), hands["left"].faces.numpy() + len(posed["right"])])
        with physics.DropTest(obj.vertices, obj.faces) as drop:
            (moved,) = drop.displacement(both, faces)
        assert moved <= 2.0                                                    # held with both hands static
        with physics.DropTest(obj.vertices, obj.faces) as drop:
            (alone,) = drop.displacement(posed["right"], hands["right"].faces.numpy())
        assert alone > moved                                                   # one palm alone does not


def test_the_same_seed_gives_the_same_pairs(pairs_on_crate):
    maker, pairs = pairs_on_crate
    again = maker.synthesise(crate(), 2, seed=0)
    assert len(again) == len(pairs)
    for (r0, l0, *_), (r1, l1, *_) in zip(pairs, again):
        np.testing.assert_array_equal(np.concatenate([r0.pose, l0.trans]), np.concatenate([r1.pose, l1.trans]))


# ------------------------------------------------------------------------------ the dataset

def test_a_two_hand_dataset_stores_pairs_and_comes_back_from_its_checkpoint(tmp_path, monkeypatch):
    from cgen_tool.synth.checkpoint import restore_checkpoint

    monkeypatch.setitem(runner._WORKER, "key", None)
    mesh_file = tmp_path / "crate.obj"
    box = trimesh.creation.box((0.30, 0.24, 0.26))
    box.export(mesh_file)
    specs = dataset.resolve_objects([str(mesh_file)])
    out, shards = tmp_path / "two", tmp_path / "checkpoint"
    kwargs = dict(per_object=1, workers=1, templates=["palms_sides"], config=FAST, progress=False, hands="two")
    manifest = runner.synthesise_dataset(out, specs, checkpoint=shards, **kwargs)
    assert manifest["settings"]["side"] == "two" and manifest["totals"]["done"] == 1
    stored = dataset.read_object(out / "crate.npz")
    width = 48 + 6 + 3
    assert stored["params"].shape == (manifest["totals"]["grasps"], 2 * width) and len(stored["params"]) == 1
    assert list(stored["templates"]) == ["palms_sides"]
    # the right hand first, then the left: mirror images of each other are far apart
    assert np.linalg.norm(stored["params"][0, width - 3:width] - stored["params"][0, -3:]) > 0.1
    with pytest.raises(CgenError, match="two-hand dataset"):
        next(dataset.object_grasps(out))
    # read back as pairs and measured as pairs
    from cgen_tool.evaluation.report import evaluate_pairs
    from cgen_tool.hand.model import hands_by_side

    (name, mesh, pairs), = dataset.object_pairs(out)
    assert name == "crate" and [(r.side, left.side) for r, left in pairs] == [("right", "left")]
    assert pairs[0][0].sample == pairs[0][1].sample == 0   # one sample: the evaluation's pairing
    with pytest.raises(CgenError, match="not 57 or 114"):
        dataset.row_grasps(stored["params"][0, :-1], 6)
    np.testing.assert_allclose(np.concatenate([pairs[0][0].pose, pairs[0][1].trans]),
                               np.concatenate([stored["params"][0, :48], stored["params"][0, -3:]]), rtol=1e-6)
    figures = evaluate_pairs(mesh, pairs, hands_by_side(HandModel.builtin("right")))
    assert figures["hand_hand_volume"] == [0.0] and figures["hand_hand_depth_2mm"] == [1.0]
    assert figures["contact_right"] == figures["contact_left"] == [1.0]
    assert max(figures["penetration_volume_right"] + figures["penetration_volume_left"]) < 3.0
    assert figures["simulation_displacement"][0] <= 2.0 and figures["keypoints_left"].shape == (1, 21, 3)
    fresh = tmp_path / "fresh"
    assert restore_checkpoint(shards, fresh, progress=False) == 1
    np.testing.assert_array_equal(dataset.read_object(fresh / "crate.npz")["params"], stored["params"])
    with pytest.raises(CgenError, match="other settings"):
        runner.synthesise_dataset(out, specs, **{**kwargs, "hands": "one", "templates": ["medium_wrap"]})

    # the pair's maps: 32 part labels, each point labelled with the nearer hand's part
    from cgen_tool.learn.maps_build import build_maps_cache
    from cgen_tool.learn.training import CVAEConfig, MapsCache, export_model, load_model, train

    cache = build_maps_cache(out, tmp_path / "maps.npz", val_fraction=0.0)
    assert cache.n_parts == 32 and MapsCache.load(tmp_path / "maps.npz").n_parts == 32
    part, contact = cache.part[0], cache.contact[0]
    touching = contact > 0.5
    assert (part[touching] < 16).any() and (part[touching] >= 16).any()      # both hands touch
    points = stored["points"]                                                # the object's own frame
    hands = {"right": HandModel.builtin("right"), "left": HandModel.builtin("left")}
    row = stored["params"][0].astype(np.float64)
    near = {}
    for side, values in (("right", row[:width]), ("left", row[width:])):
        g = dataset_grasp(side, values)
        with torch.no_grad():
            v = hands[side].skin_grasp(g).vertices[0].double().numpy()
        near[side] = np.linalg.norm(points[:, None] - v[None], axis=-1).min(1)
    on_right = touching & (part < 16)
    assert (near["right"][on_right] < near["left"][on_right]).all()
    assert (near["left"][touching & (part >= 16)] < near["right"][touching & (part >= 16)]).all()
    np.testing.assert_allclose(np.linalg.norm(cache.direction[0].astype(np.float64), axis=-1), 1.0, atol=2e-3)
    # a two-hand model trains on it (tiny, one epoch) and keeps its 32 labels
    train(cache, tmp_path / "train", CVAEConfig.tiny(), epochs=1, batch_size=1, kl_warmup_epochs=0,
          n_points=256, progress=False, log=lambda line: None)
    model = load_model(export_model(tmp_path / "train" / "last.pt", tmp_path / "two.pt"))
    assert model.config.n_parts == 32


def test_pair_diversity_sees_where_the_left_hand_is_not_where_the_pair_is():
    rng = np.random.default_rng(0)
    right = rng.normal(0, 0.03, (30, 21, 3))
    left = right + np.array([0.3, 0.0, 0.0]) + rng.normal(0, 0.01, (30, 21, 3))
    base = metrics.pair_diversity(right, left)
    turn = trimesh.transformations.rotation_matrix(0.7, [0, 1, 0])[:3, :3]
    moved = [k @ turn.T + np.array([1.0, 2.0, 3.0]) for k in (right, left)]   # the whole pair moved
    np.testing.assert_allclose(metrics.pair_diversity(*moved), base, atol=1e-9)
    spread = left + rng.normal(0, 0.1, (30, 1, 3))                            # the left hand placed anywhere
    assert metrics.pair_diversity(right, spread)[1] > base[1] + 2.0
    with pytest.raises(ValueError, match="two keypoint sets"):
        metrics.pair_diversity(right, left[:, :20])


def dataset_grasp(side: str, values: np.ndarray):
    from cgen_tool.core.types import Grasp

    return Grasp(side, values[:48], values[48:-3], values[-3:])
