"""The hand-hand term, the two-hand metrics and the sequence clean-up.

Clips of hands pressed into each other (``two_hand_clips.pressed_hands``) are cleaned and
measured on the full hand meshes: the hands come out of each other, the frames that touched
still touch, and the motion is no rougher than it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cli_run import assert_one_line_error, run_cli
from PIL import Image
from two_hand_clips import pressed_hands

from cgen_tool.contact.hand_hand import HandHandTerm
from cgen_tool.contact.sequence_cleanup import clean_up_sequence
from cgen_tool.core.sequence import HandTrack, TwoHandSequence, read_sequence, trimmed, write_sequence
from cgen_tool.hand.model import HandModel, hands_by_side
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.measure.metrics import hand_hand_penetration, keypoint_acceleration
from cgen_tool.measure.touch import posed_tracks, skinned_tracks
from cgen_tool.render.sequence_preview import CONTACT_COLORS, frame_meshes


@pytest.fixture(scope="module")
def hand_for():
    return hands_by_side(HandModel.builtin("right"))


def skinned(clip: TwoHandSequence, hand_for) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {side: (p.vertices.double().numpy(), p.keypoints.double().numpy())
            for side, p in skinned_tracks(clip, hand_for).items()}


def measured(clip: TwoHandSequence, hand_for) -> dict:
    meshes = skinned(clip, hand_for)
    faces = {side: hand_for(side).faces.numpy() for side in meshes}
    pairs = [hand_hand_penetration(meshes["right"][0][f], faces["right"], meshes["left"][0][f], faces["left"])
             for f in range(clip.frames)]
    return {"volume": np.array([p.volume_cm3 for p in pairs]), "depth": np.array([p.depth_mm for p in pairs]),
            "touching": np.array([p.touching() for p in pairs]),
            "acceleration": np.mean([keypoint_acceleration(meshes[s][1], clip.fps) for s in meshes])}


@pytest.fixture(scope="module", params=[("backs", 10.0, 1.0), ("palms", 20.0, 0.2)], ids=["backs", "palms"])
def cleaned(request, hand_for):
    facing, press_mm, curl = request.param
    clip = pressed_hands(24, press_mm, curl=curl, facing=facing)
    out, report = clean_up_sequence(clip, hand_for)
    return clip, out, report


def test_the_cleaned_hands_are_out_of_each_other_and_still_touch(cleaned, hand_for):
    clip, out, report = cleaned
    before, after = measured(clip, hand_for), measured(out, hand_for)
    assert before["volume"].mean() > 0.3 and before["depth"].max() > 5.0    # the input really is pushed in
    assert after["volume"].mean() <= 0.2 * 0.25, after["volume"]             # the bar is 0.2 cm3
    assert after["depth"].max() < 2.5, after["depth"]
    kept = (before["touching"] & after["touching"]).sum()
    assert before["touching"].sum() >= 8 and kept >= 0.9 * before["touching"].sum(), (before, after)
    assert after["acceleration"] <= before["acceleration"]
    assert report.inside_before > report.inside_after or report.deepest_after_mm < 0.5 * report.deepest_before_mm
    # Small corrections: nothing jumps, and the poses and shapes stay what they were where it mattered.
    for side in ("right", "left"):
        moved = np.linalg.norm(out.tracks[side].trans - clip.tracks[side].trans, axis=1)
        assert moved.max() < 0.008, moved
        np.testing.assert_array_equal(out.tracks[side].shape, clip.tracks[side].shape)
        np.testing.assert_array_equal(out.tracks[side].present, clip.tracks[side].present)


def test_no_joint_goes_further_outside_its_limits(cleaned, hand_for):
    clip, out, _ = cleaned
    for side in ("right", "left"):
        hand = hand_for(side)
        t = lambda a: torch.as_tensor(a, dtype=hand.dtype)  # noqa: E731
        before = hand.limit_violation(t(clip.tracks[side].pose))
        after = hand.limit_violation(t(out.tracks[side].pose))
        assert bool((after <= before + 1e-4).all()), (before, after)


def test_the_term_measures_the_depth_the_meshes_have(hand_for):
    """The SDF term's deepest watched vertex agrees with the meshes' deepest vertex (the
    watched vertices are a subset, so the term may read a little less, never much more)."""
    clip = pressed_hands(9, 10.0, facing="backs")
    right, left = hand_for("right"), hand_for("left")
    shape = right.default_shape()
    term = HandHandTerm.for_hands(cached_hand_sdf(right, shape), cached_hand_sdf(left, shape), shape_a=shape,
                                  shape_b=shape)
    t = lambda a: torch.as_tensor(a, dtype=right.dtype)  # noqa: E731
    with torch.no_grad():
        posed = [hand_for(s).skin(t(clip.tracks[s].pose), t(clip.tracks[s].shape), t(clip.tracks[s].trans))
                 for s in ("right", "left")]
        depth_mm = term.distances(*posed).depth().numpy() * 1000
    meshes = measured(clip, hand_for)["depth"]
    assert meshes.max() > 5.0
    assert np.all(depth_mm <= meshes + 1.0) and np.all(depth_mm >= meshes - 1.5), (depth_mm, meshes)


def test_a_sequence_without_both_hands_together_is_left_as_it_was(hand_for):
    clip = pressed_hands(6, 10.0)
    right = clip.tracks["right"]
    left = clip.tracks["left"]
    apart = TwoHandSequence(clip.fps, {"right": HandTrack(right.pose, right.shape, right.trans,
                                                          np.array([1, 1, 1, 0, 0, 0], bool)),
                                       "left": HandTrack(left.pose, left.shape, left.trans,
                                                         np.array([0, 0, 0, 1, 1, 1], bool))})
    out, report = clean_up_sequence(apart, hand_for)
    assert out is apart and report.frames_together == 0 and "nothing to do" in report.summary()
    one = trimmed(TwoHandSequence(clip.fps, {"right": right}), 0)
    assert clean_up_sequence(one, hand_for)[0] is one


def test_metrics_of_two_boxes():
    """Boxes stand in for hands: the shared volume, the deepest vertex (a corner of each box
    inside the other) and the gap are known exactly."""
    import trimesh

    a = trimesh.creation.box((0.02, 0.02, 0.02))
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    b.apply_translation((0.015, 0.005, 0.005))                  # overlap 5 x 15 x 15 mm
    inside = hand_hand_penetration(a.vertices, a.faces, b.vertices, b.faces)
    assert inside.volume_cm3 == pytest.approx(0.5 * 1.5 * 1.5, rel=0.02)
    assert inside.depth_mm == pytest.approx(5.0, abs=0.01) and inside.touching()
    b.apply_translation((0.008, 0.0, 0.0))                      # now 3 mm apart along x
    apart = hand_hand_penetration(a.vertices, a.faces, b.vertices, b.faces)
    assert apart.volume_cm3 == 0.0 and apart.depth_mm == 0.0
    assert apart.gap_mm == pytest.approx(3.0, abs=0.01) and not apart.touching()


def test_keypoint_acceleration_of_a_throw():
    """x = a t² / 2 sampled at 30 fps has acceleration a throughout; absent frames are skipped."""
    fps, a = 30.0, 2.5
    t = np.arange(12) / fps
    keypoints = np.zeros((12, 21, 3))
    keypoints[..., 1] = (0.5 * a * t ** 2)[:, None]
    assert keypoint_acceleration(keypoints, fps) == pytest.approx(a, rel=1e-9)
    jumpy = keypoints.copy()
    jumpy[6] += 1.0
    present = np.ones(12, bool)
    present[6] = False
    assert keypoint_acceleration(jumpy, fps, present) == pytest.approx(a, rel=1e-9)
    assert np.isnan(keypoint_acceleration(keypoints[:2], fps))


def test_skinning_only_some_vertices_gives_those_of_the_full_skin(hand_for):
    hand = hand_for("left")
    pose = hand.project_to_limits(torch.randn(3, 48, generator=torch.Generator().manual_seed(4)) * 0.3)
    trans = torch.tensor([[0.01, 0.02, 0.03]]).expand(3, -1)
    only = hand.spread_vertices(10)
    full = hand.skin(pose, hand.default_shape(), trans)
    part = hand.skin(pose, hand.default_shape(), trans, only=only)
    torch.testing.assert_close(part.vertices, full.vertices[:, only])
    torch.testing.assert_close(part.keypoints, full.keypoints)
    assert len(only) == 160 and set(hand.part_labels[only].tolist()) == set(range(16))


def test_the_cli_cleans_up_and_draws_a_sequence(monkeypatch, capsys, tmp_path):
    write_sequence(tmp_path / "pressed.npz", pressed_hands(12, 20.0, curl=0.2))
    code, out, err = run_cli(monkeypatch, capsys, "sequence", str(tmp_path / "pressed.npz"), "--clean-up",
                             "--out", str(tmp_path / "clean.json"), "--sheet", str(tmp_path / "sheet.png"),
                             "--gif", str(tmp_path / "clip.gif"), "--stage", str(tmp_path / "clip.usda"),
                             "--meshes", str(tmp_path / "meshes"))
    assert code == 0, err
    assert "clean-up over 12 two-hand frames" in out and "touching kept in" in out
    clean = read_sequence(tmp_path / "clean.json")
    assert clean.frames == 12 and set(clean.tracks) == {"right", "left"}
    with Image.open(tmp_path / "sheet.png") as sheet:
        assert sheet.size == (4 * 320, 2 * (240 + 20))
    with Image.open(tmp_path / "clip.gif") as gif:
        assert gif.n_frames == 12 and gif.size == (320, 240)
    meshes = sorted((tmp_path / "meshes").iterdir())
    assert len(meshes) == 24 and meshes[0].name == "pressed_left_0000.obj" and "wrote 24 hand meshes" in out
    # The stage's contact primvar: in every frame the cleaned hands' contact, nothing while apart.
    from pxr import Usd, UsdGeom

    from cgen_tool.measure.touch import sequence_contacts

    expected = sequence_contacts(clean, hands_by_side(HandModel.builtin("right")))
    stage = Usd.Stage.Open(str(tmp_path / "clip.usda"))
    for side in ("right", "left"):
        title = side.title()
        contact = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(f"/Root/{title}Hand/{title}HandMesh")).GetPrimvar("contact")
        assert contact.GetInterpolation() == UsdGeom.Tokens.vertex
        for frame in range(12):
            np.testing.assert_allclose(contact.Get(float(1 + frame)), expected[side][frame], atol=6e-4)
        assert expected[side][0].max() == 0.0 and expected[side][6].max() > 0.5


def test_touching_skin_is_drawn_in_its_hands_contact_colour(hand_for):
    clip = pressed_hands(9, 10.0, facing="backs")
    posed = posed_tracks(clip, hand_for)
    apart, pressed = frame_meshes(clip, hand_for, posed, 0), frame_meshes(clip, hand_for, posed, 4)
    for side, mesh in zip(("right", "left"), pressed):
        touching = np.all(np.isclose(mesh.colors, CONTACT_COLORS[side]), axis=1)
        assert 10 < touching.sum() < 0.5 * len(touching), touching.sum()
    for mesh in apart:
        assert not any(np.all(np.isclose(mesh.colors, c), axis=1).any() for c in CONTACT_COLORS.values())


def test_cli_bad_picture_paths_are_one_line_errors(monkeypatch, capsys, tmp_path):
    write_sequence(tmp_path / "pressed.npz", pressed_hands(3, 10.0))
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(tmp_path / "pressed.npz"), "--sheet",
                           str(tmp_path / "sheet.jpg"))
    assert_one_line_error(code, err, "sheet.jpg", "--sheet writes a .png file")
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(tmp_path / "pressed.npz"))
    assert_one_line_error(code, err, "nothing to write")
