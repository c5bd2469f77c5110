"""The joint two-hand solver: two-hand maps split per hand, both hands fitted at once, and
the hand-hand term keeping them apart where their maps ask for the same place."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from cgen_tool.contact.maps import compute_pair_maps
from cgen_tool.contact.pair_solver import PairSolver, mirrored_pose, split_pair_maps
from cgen_tool.contact.solver import ContactSolver
from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MIRROR, mirror_pose
from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.measure import metrics
from cgen_tool.objects.loading import sample_surface
from cgen_tool.objects.sdf import ObjectSDF
from cgen_tool.synth.bimanual import PairSynthesiser, hand_templates, load_pair_templates
from cgen_tool.synth.synthesiser import SynthesisConfig, Synthesiser

FAST = {"batch": 16, "max_rounds": 1, "refine_steps": 50, "push_steps": 12, "sweep_steps": 14,
        "penetration_volume": False}


def crate() -> ObjectMesh:
    """26 x 24 x 26 cm: square across, so a quarter turn about y maps a side face onto another."""
    mesh = trimesh.creation.box((0.26, 0.24, 0.26))
    return ObjectMesh("crate", mesh.vertices, mesh.faces.copy())


def posed(hand: HandModel, grasp: Grasp, mirrored: bool = False):
    """The grasp's hand posed with the right hand: a left grasp as its mirror (the solver's frame)."""
    pose, trans = (mirror_pose(grasp.pose), grasp.trans @ MIRROR) if mirrored else (grasp.pose, grasp.trans)
    t = lambda a: torch.as_tensor(np.asarray(a)[None], dtype=hand.dtype)  # noqa: E731
    with torch.no_grad():
        return hand.skin(t(pose), t(grasp.shape), t(trans))


@pytest.fixture(scope="module")
def setting(one_thread):
    hand = HandModel.builtin("right")
    templates = load_pair_templates(["palms_sides"])
    maker = PairSynthesiser(templates, synth=Synthesiser(hand, hand_templates(templates, hand), SynthesisConfig(**FAST)))
    obj = crate()
    pairs = maker.synthesise(obj, 2, seed=0)
    assert pairs
    points, normals = sample_surface(obj, 2048, seed=0)
    solver = ContactSolver(hand)
    return hand, obj, pairs, points, normals, PairSolver(solver)


def pair_maps(hand, sdf, points, normals, right_posed, left_mirrored) -> ContactMaps:
    with torch.no_grad():
        c, p, d = compute_pair_maps(torch.as_tensor(points, dtype=hand.dtype)[None], right_posed, left_mirrored, sdf)
    return ContactMaps(points, normals, c[0].numpy(), p[0].numpy(), d[0].numpy())


def test_split_maps_give_each_hand_its_own_parts_and_the_left_its_own_frames():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3))
    direction = rng.normal(size=(50, 3))
    part = np.arange(50) % 32
    maps = ContactMaps(points, points, np.full(50, 0.8), part, direction)
    right, left = split_pair_maps(maps)
    assert (right.contact[part >= 16] == 0).all() and (left.contact[part < 16] == 0).all()
    np.testing.assert_array_equal(right.part[part < 16], part[part < 16])
    np.testing.assert_array_equal(left.part[part >= 16], part[part >= 16] - 16)
    np.testing.assert_allclose(left.direction, direction * [1, 1, -1])
    with pytest.raises(CgenError, match="0..31"):
        split_pair_maps(ContactMaps(points, points, np.ones(50), np.full(50, 32), direction))


def test_a_mirrored_right_hand_is_the_left_hand():
    right, left = HandModel.builtin("right"), HandModel.builtin("left")
    rng = np.random.default_rng(1)
    grasp = Grasp("left", rng.normal(0, 0.3, 48), right.default_shape()[0].numpy(), rng.normal(0, 0.05, 3))
    with torch.no_grad():
        direct = left.skin_grasp(grasp)
    via = mirrored_pose(posed(right, grasp, mirrored=True))
    for name in ("vertices", "joint_positions", "joint_rotations", "keypoints"):
        np.testing.assert_allclose(getattr(via, name).numpy(), getattr(direct, name).numpy(), atol=1e-5)


def test_both_hands_come_back_from_their_maps(setting):
    hand, obj, pairs, points, normals, pair_solver = setting
    sdf = pair_solver.solver.sdf
    maps = [pair_maps(hand, sdf, points, normals, posed(hand, r), posed(hand, left, mirrored=True))
            for r, left, *_ in pairs]
    solved = pair_solver.solve(maps, preset="fast", seed=0, object_sdf=ObjectSDF(obj.vertices, obj.faces))
    hands = {"right": hand, "left": hand.mirrored()}
    for (r, left), (r0, l0, *_) in zip(solved, pairs):
        assert (r.side, left.side) == ("right", "left")
        vertices = {}
        for g, truth in ((r, r0), (left, l0)):
            with torch.no_grad():
                v = hands[g.side].skin_grasp(g).vertices[0].double().numpy()
                v0 = hands[g.side].skin_grasp(truth).vertices[0].double().numpy()
            vertices[g.side] = v
            assert np.linalg.norm(v - v0, axis=1).mean() < 0.025               # the hand it was made from
            d = metrics.signed_distances(v, obj.vertices, obj.faces)
            assert -0.008 < d.min() < 0.002                                     # on the crate, not through it
        between = metrics.hand_hand_penetration(vertices["right"], hand.faces.numpy(), vertices["left"],
                                                hands["left"].faces.numpy())
        assert between.depth_mm == 0.0 and r.scores["hand_hand_depth_mm"] == left.scores["hand_hand_depth_mm"] == 0.0


def test_pairs_solved_in_two_forked_processes_are_the_pairs_of_one(setting, monkeypatch):
    import functools

    from cgen_tool.generation import pipeline as generation

    hand, obj, pairs, points, normals, pair_solver = setting
    sdf = pair_solver.solver.sdf
    maps = [pair_maps(hand, sdf, points, normals, posed(hand, r), posed(hand, left, mirrored=True))
            for r, left, *_ in pairs]
    maps = (maps * 2)[:4]
    solve = functools.partial(pair_solver.solve, preset="fast", seed=0, object_sdf=ObjectSDF(obj.vertices, obj.faces))
    here = solve(maps)
    monkeypatch.setattr(generation, "MAPS_A_WORKER", 2)
    forked = generation.shared_out(solve, maps, processes=2)
    assert len(forked) == 4
    for a, b in zip(here, forked):                  # the same pairs, in the same order
        for x, y in zip(a, b):
            assert x.side == y.side
            np.testing.assert_allclose(y.pose, x.pose, atol=1e-4)
            np.testing.assert_allclose(y.trans, x.trans, atol=1e-5)
    assert np.abs(here[0][0].trans - here[1][0].trans).max() > 0.01      # and the pairs differ


def moved(pose: HandPose, rotation: np.ndarray, shift: np.ndarray) -> HandPose:
    """Posed hands turned by ``rotation`` about the origin, then shifted."""
    r = torch.as_tensor(rotation, dtype=pose.vertices.dtype)
    t = torch.as_tensor(shift, dtype=pose.vertices.dtype)
    return HandPose(vertices=pose.vertices @ r.T + t, joint_rotations=r @ pose.joint_rotations,
                    joint_positions=pose.joint_positions @ r.T + t, keypoints=pose.keypoints @ r.T + t)


def test_hands_asked_for_the_same_place_are_kept_out_of_each_other(setting):
    hand, obj, pairs, points, normals, pair_solver = setting
    # One hand on the crate's +x face, and as the left hand its mirror image about the plane
    # z = c through its middle: the two hands' maps ask for overlapping places on that face.
    right = posed(hand, pairs[0][0])
    centre = right.vertices[0].mean(0).numpy()
    turn = np.arctan2(centre[2], centre[0])                        # the face it is on, turned to +x
    quarter = np.round(turn / (np.pi / 2)) * np.pi / 2
    c, s_ = np.cos(quarter), np.sin(quarter)
    right = moved(right, np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]), np.zeros(3))
    z = float(right.vertices[0, :, 2].mean())
    left_mirrored = moved(right, np.eye(3), np.array([0.0, 0.0, -2 * z]))   # mirrored back: the same hand, shifted
    v_right = right.vertices[0].double().numpy()
    asked = metrics.hand_hand_penetration(v_right, hand.faces.numpy(), mirrored_pose(left_mirrored).vertices[0]
                                          .double().numpy(), hand.mirrored().faces.numpy())
    assert asked.depth_mm > 10.0 and v_right[:, 0].mean() > 0.13               # deep, and on the +x face
    maps = pair_maps(hand, pair_solver.solver.sdf, points, normals, right, left_mirrored)
    (r, left), = pair_solver.solve([maps], preset="fast", seed=0, object_sdf=ObjectSDF(obj.vertices, obj.faces))
    with torch.no_grad():
        v_r = hand.skin_grasp(r).vertices[0].double().numpy()
        v_l = hand.mirrored().skin_grasp(left).vertices[0].double().numpy()
    between = metrics.hand_hand_penetration(v_r, hand.faces.numpy(), v_l, hand.mirrored().faces.numpy())
    assert between.depth_mm <= 2.0 and between.volume_cm3 <= 0.2, (asked, between)   # the targets for pairs
    np.testing.assert_allclose(r.scores["hand_hand_depth_mm"], between.depth_mm, atol=2.0)


def test_maps_with_no_contact_for_one_hand_are_refused(setting):
    _, _, _, points, normals, pair_solver = setting
    only_right = ContactMaps(points, normals, np.full(len(points), 0.9), np.zeros(len(points), int),
                             np.tile([1.0, 0.0, 0.0], (len(points), 1)))
    with pytest.raises(CgenError, match="the left hand's: .*contact map is empty"):
        pair_solver.solve([only_right], preset="fast")


def test_the_selection_keeps_pairs_that_hold_and_drops_one_whose_hand_let_go(setting):
    from cgen_tool.generation.selection import keep_holding_pairs
    from cgen_tool.hand.model import hands_by_side

    hand, obj, pairs, *_ = setting
    assert len(pairs) == 2
    copy = lambda g: Grasp(g.side, g.pose.copy(), g.shape.copy(), g.trans.copy())  # noqa: E731
    right, left = copy(pairs[0][0]), copy(pairs[0][1])
    left.trans = left.trans + 0.1 * np.sign(left.trans - right.trans)               # let go: 10 cm off
    candidates = [(copy(r), copy(lf)) for r, lf, *_ in pairs] + [(right, left)]
    kept = keep_holding_pairs(obj, candidates, 2, hands_by_side(hand), processes=1)
    assert [c for c in candidates if any(c is k for k in kept)] == candidates[:2]     # in order, the loose one out
    for r, lf in kept:
        for g in (r, lf):
            assert g.scores["sim_displacement_cm"] <= 2.0 and g.scores["hand_hand_volume_cm3"] == 0.0
            assert {"penetration_volume_cm3", "hand_hand_depth_mm", "thumb_opposition"} <= set(g.scores)
    assert right.scores["sim_displacement_cm"] > 2.0                                   # measured, and it fell


@pytest.fixture(scope="module")
def two_hand_model(setting, tmp_path_factory) -> Path:
    """A tiny two-hand model file: 60 steps on the crate pairs' maps, enough to give maps with
    contact for both hands on the crate."""
    from cgen_tool.learn.training import CVAEConfig, MapsCache, export_model, train

    hand, obj, pairs, points, normals, pair_solver = setting
    maps = [pair_maps(hand, pair_solver.solver.sdf, points, normals, posed(hand, r), posed(hand, left, mirrored=True))
            for r, left, *_ in pairs]
    cache = MapsCache(points=np.stack([points - points.mean(0)] * len(maps)).astype(np.float32),
                      normals=np.stack([normals] * len(maps)).astype(np.float32),
                      contact=np.stack([m.contact for m in maps]), part=np.stack([m.part for m in maps]),
                      direction=np.stack([m.direction for m in maps]), object_id=np.zeros(len(maps), int),
                      split=np.array(["train"] * len(maps)), n_parts=32)
    folder = tmp_path_factory.mktemp("two_hand_model")
    train(cache, folder / "train", CVAEConfig.tiny(), epochs=60, batch_size=2, lr=3e-3, kl_warmup_epochs=0,
          n_points=256, progress=False, log=lambda line: None)
    return export_model(folder / "train" / "last.pt", folder / "two.pt")


def test_generation_gives_pairs_of_one_sample_and_refuses_what_two_hands_cannot_do(setting, two_hand_model):
    """The tiny two-hand model's samples become right-left pairs sharing a sample number; a
    one-hand model and an object too small for two hands are refused."""
    from cgen_tool.generation.pipeline import GenerateRequest, generate_pairs, load_generator
    from cgen_tool.learn.training import load_model

    hand, obj, pairs, points, normals, pair_solver = setting
    model = load_model(two_hand_model)
    request = GenerateRequest(samples=1, candidates=4.0, preset="fast", seed=0)
    grasps = generate_pairs(obj, model, pair_solver.solver, request)
    assert [(g.side, g.sample) for g in grasps] == [("right", 0), ("left", 0)]
    for g in grasps:
        assert {"sim_displacement_cm", "hand_hand_depth_mm", "penetration_volume_cm3"} <= set(g.scores)
        assert np.isfinite(g.pose).all() and np.isfinite(g.trans).all()
    # the object's colours: where the right hand's map touches red, the left's blue
    from exporters.looks import hand_contacts, object_colors

    dense = ObjectMesh(obj.name, *trimesh.remesh.subdivide_to_size(obj.vertices, obj.faces, 0.01))
    contacts, colours = hand_contacts(dense, grasps), object_colors(dense, grasps)
    assert set(contacts) == {"right", "left"}
    for side, (mine, other) in (("right", (0, 2)), ("left", (2, 0))):
        touched = contacts[side] > 0.5
        assert touched.any() and (colours[touched, mine] > colours[touched, other] + 0.2).all()
    with pytest.raises(CgenError, match="two-hand model .*32 part labels.*16"):
        generate_pairs(obj, load_generator(), pair_solver.solver, request)
    ball = trimesh.creation.icosphere(3, 0.04)
    with pytest.raises(CgenError, match="8 cm across is too small for two hands .*--side either"):
        generate_pairs(ObjectMesh("ball", ball.vertices, ball.faces), model, pair_solver.solver, request)


def test_generate_side_two_writes_pairs_with_the_shipped_model_and_refuses_a_small_object(two_hand_model, tmp_path,
                                                                                        monkeypatch, capsys):
    import json

    from cli_run import assert_one_line_error, run_cli

    crate_file = tmp_path / "crate.obj"
    trimesh.creation.box((0.26, 0.24, 0.26)).export(crate_file)
    code, out, err = run_cli(monkeypatch, capsys, "generate", str(crate_file), "--units", "m", "--side", "two",
                             "--model", str(two_hand_model), "-n", "1", "--candidates", "4", "--preset", "fast",
                             "--no-previews", "--out", str(tmp_path / "out"))
    assert code == 0, err
    folder = tmp_path / "out" / "crate"
    assert (folder / "hand_000_right.obj").exists() and (folder / "hand_000_left.obj").exists()
    records = json.loads((folder / "grasps.json").read_text())["grasps"]
    assert [(r["side"], r["sample"]) for r in records] == [("right", 0), ("left", 0)]
    assert "wrote 2 grasps" in out and "(1 two-hand pair)" in out
    code, out, err = run_cli(monkeypatch, capsys, "generate", str(crate_file), "--units", "m", "--side", "two",
                             "-n", "1", "--candidates", "1", "--preset", "fast", "--no-previews",
                             "--out", str(tmp_path / "shipped"))
    assert code == 0, err
    document = json.loads((tmp_path / "shipped" / "crate" / "grasps.json").read_text())
    assert document["extra"]["provenance"]["model"]["file"] == "contactgen_two.pt"   # the shipped two-hand model
    assert [r["side"] for r in document["grasps"]] == ["right", "left"]
    ball_file = tmp_path / "ball.obj"
    trimesh.creation.icosphere(3, 0.04).export(ball_file)
    code, out, err = run_cli(monkeypatch, capsys, "generate", str(ball_file), "--units", "m", "--side", "two",
                             "--out", str(tmp_path / "none"))
    assert_one_line_error(code, err, "too small for two hands")
    assert "--side either" in err and not (tmp_path / "none").exists()


def test_a_results_folder_numbers_a_pair_as_one_sample(setting, tmp_path):
    """Beside a one-hand sample, a pair's hands are one sample: hand_000_right/left, one
    number in grasps.json, one stage variant with both hands, one preview row."""
    import json

    from pxr import Usd

    from cgen_tool.hand.model import hands_by_side
    from cgen_tool.results.folder import ExportOptions, write_object_results
    from exporters.params import read_params

    hand, obj, pairs, *_ = setting
    right, left = (Grasp(g.side, g.pose, g.shape, g.trans, sample=0) for g in pairs[0][:2])
    alone = Grasp("right", pairs[1][0].pose, pairs[1][0].shape, pairs[1][0].trans)
    folder = write_object_results(tmp_path, "crate", obj, [right, left, alone], hands_by_side(hand),
                                  ExportOptions(turntable=True))
    names = sorted(p.name for p in folder.iterdir())
    assert {"hand_000_right.obj", "hand_000_left.obj", "hand_001.obj", "preview.png", "turntable.gif"} <= set(names)
    assert "hand_002.obj" not in names
    assert [r["sample"] for r in json.loads((folder / "grasps.json").read_text())["grasps"]] == [0, 0, 1]
    assert [g.sample for g in read_params(folder / "grasps.json")] == [0, 0, None]
    stage = Usd.Stage.Open(str(folder / "stage.usda"))
    assert stage.GetPrimAtPath("/Root").GetVariantSet("sample").GetVariantNames() == ["sample_000", "sample_001"]
    mesh = trimesh.load(folder / "hand_000_left.obj", process=False, force="mesh")
    with torch.no_grad():
        expected = hand.mirrored().skin_grasp(left).vertices[0].double().numpy()
    from scipy.spatial import cKDTree

    gaps, _ = cKDTree(expected).query(np.asarray(mesh.vertices))   # (vertices split at UV seams repeat)
    assert gaps.max() < 1e-5 and len(np.unique(np.asarray(mesh.vertices).round(6), axis=0)) == len(expected)
    from PIL import Image

    with Image.open(folder / "preview.png") as image:
        width, height = image.size
    assert width == 4 * 320 and 240 < height < 2 * 240          # one row of four views: two samples, not three


def test_the_app_generates_two_hand_pairs_edits_either_hand_and_exports_them(two_hand_model, tmp_path):
    """Side "two" in the app: each pair is one sample with both hands drawn; the Edit panel
    moves the hand it is set to, undo restores it, and the export keeps pairs together."""
    import json

    from cgen_tool.app.desktop import viewport
    from cgen_tool.app.desktop.model import AppModel

    crate_file = tmp_path / "crate.obj"
    trimesh.creation.box((0.26, 0.24, 0.26)).export(crate_file)
    app = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    try:
        assert app.open_object(crate_file, units="m")
        s = app.settings
        s.side, s.samples, s.preset, s.candidates, s.model = "two", 2, "fast", 4.0, str(two_hand_model)
        assert app.generate() and app.wait(600), app.message
        assert len(app.samples) == 2 and all(x.partner is not None for x in app.samples), app.message
        assert app.message.startswith("2 two-hand samples")
        first = app.samples[0]
        assert (first.grasp.side, first.partner.side) == ("right", "left")
        assert first.score("penetration") == pytest.approx(first.grasp.scores["penetration_volume_cm3"]
                                                           + first.partner.scores["penetration_volume_cm3"])
        app.select(0)
        drawn = viewport.hand_meshes(app, None)
        assert len(drawn) == 2 and not np.allclose(drawn[0].base_color, drawn[1].base_color)
        frames = viewport.approach_frames(app)
        n_vertices = len(app.hand("right").rest_vertices)
        assert len(frames) == 2 and frames[0].shape[0] > 2 and frames[0].shape == frames[1].shape
        assert frames[0].shape[1] == n_vertices
        # the open hands of the approach are farther from each other than the grasping ones
        gap = [np.linalg.norm(frames[0][k].mean(0) - frames[1][k].mean(0)) for k in (0, -1)]
        assert gap[0] > gap[1]
        app.edit_side = "left"
        app.nudge((0.0, 0.01, 0.0))
        edited = app.samples[0]
        np.testing.assert_allclose(edited.partner.trans - first.partner.trans, [0.0, 0.01, 0.0])
        np.testing.assert_array_equal(edited.grasp.trans, first.grasp.trans)
        assert edited.partner.sample == first.partner.sample and edited.edited
        app.undo()
        np.testing.assert_array_equal(app.samples[0].partner.trans, first.partner.trans)
        app.mark("discard", 0)
        assert app.export(tmp_path / "exported") and app.wait(600), app.message
        folder = tmp_path / "exported" / "crate"
        assert (folder / "hand_000_right.obj").exists() and (folder / "hand_000_left.obj").exists()
        assert not (folder / "hand_001_right.obj").exists()
        records = json.loads((folder / "grasps.json").read_text())["grasps"]
        assert [(r["side"], r["sample"]) for r in records] == [("right", 0), ("left", 0)]
        np.testing.assert_allclose(records[1]["trans"], app.samples[1].partner.trans, atol=1e-9)
    finally:
        app.close()


def box_patch_maps(right_face: tuple[int, int], left_face: tuple[int, int], left_weight: float = 1.0) -> ContactMaps:
    """Two-hand maps on a 30 x 20 x 20 cm box: each hand touching a 5 cm patch of one face,
    given as (axis, sign) (on one face, the hands side by side); the left hand's contact
    ``left_weight``."""
    box = trimesh.creation.box((0.3, 0.2, 0.2))
    points, faces = trimesh.sample.sample_surface_even(box, 3000, seed=0)
    normals = box.face_normals[faces]
    contact, part = np.zeros(len(points)), np.zeros(len(points), int)
    for (axis, sign), label, weight, shift in ((right_face, 0, 1.0, -0.07), (left_face, 16, left_weight, 0.07)):
        centre = np.zeros(3)
        centre[(axis + 1) % 3] = shift
        on = np.isclose(normals[:, axis], sign)
        on &= np.linalg.norm(np.delete(points - centre, axis, 1), axis=1) < 0.05   # a patch on the face
        contact[on], part[on] = weight, label + 1
    return ContactMaps(points, normals, contact, part, np.tile([0.0, 0.0, 1.0], (len(points), 1)))


def test_pair_support_is_high_for_hands_that_press_together_or_carry_from_below():
    """Two patches of a box's surface: opposite faces and both under it hold, one face alone
    or two adjacent faces do not, and a hand with little contact counts for little."""
    from cgen_tool.contact.pair_solver import FULL_CONTACT_POINTS, pair_support

    maps = box_patch_maps
    assert pair_support(maps((0, 1), (0, -1))) == pytest.approx(1.0)      # palms on the two ends
    assert pair_support(maps((1, -1), (1, -1))) == pytest.approx(1.0)     # both under it
    assert pair_support(maps((0, 1), (0, 1))) == 0.0                      # both on one end
    assert pair_support(maps((0, 1), (2, 1))) == pytest.approx(0.0, abs=1e-9)   # two faces at a right angle
    few = maps((0, 1), (0, -1), left_weight=0.0)
    assert pair_support(few) == 0.0                                       # the left hand does not touch
    weak = maps((0, 1), (0, -1), left_weight=0.1)
    share = np.clip(split_pair_maps(weak)[1].contact, 0, 1).sum() / FULL_CONTACT_POINTS
    assert 0.0 < share < 1.0 and pair_support(weak) == pytest.approx(share)


def test_the_maps_solved_are_spread_over_where_the_hands_touch():
    """Three maps whose hands press a box from opposite faces, two of them the same: two are
    chosen, the best supported alone, or, as generation chooses, two whose hands lie apart."""
    from cgen_tool.contact.pair_solver import contact_centres, pair_support
    from cgen_tool.generation.pipeline import choose_pair_maps

    ends, same, sides = box_patch_maps((0, 1), (0, -1)), box_patch_maps((0, 1), (0, -1)), \
        box_patch_maps((2, 1), (2, -1), left_weight=0.2)
    assert pair_support(ends) == pytest.approx(1.0) and 0.5 < pair_support(sides) < 0.9
    apart_cm = np.linalg.norm(contact_centres(ends) - contact_centres(sides)) * 100
    assert 20.0 < apart_cm < 40.0

    def chosen(maps, **weight):
        return [next(k for k, m in enumerate(maps) if m is c) for c in choose_pair_maps(maps, 2, **weight)]

    assert chosen([ends, sides, same], spread_weight=0.0) == [0, 2]
    assert chosen([ends, sides, same]) == [0, 1]
    assert chosen([ends, box_patch_maps((0, 1), (0, -1), left_weight=0.0)]) == [0]   # the left hand has no contact
