"""Two-hand sequences: the JSON and NPZ forms round-trip and refuse bad files in one line, and
a sequence's USD stage validates and skins both hands as hand.skin poses them, frame by frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom, UsdSkel, UsdValidation
from usd_read import skinned_points

from cgen_tool.core.errors import CgenError
from cgen_tool.core.sequence import HandTrack, TwoHandSequence, read_sequence, write_sequence
from cgen_tool.hand.model import HandModel
from exporters.usd import export_sequence_stage

FRAMES = 12
MM = 1e-3


@pytest.fixture(scope="module")
def hands() -> dict[str, HandModel]:
    return {side: HandModel.builtin(side) for side in ("right", "left")}


@pytest.fixture(scope="module")
def sequence(hands) -> TwoHandSequence:
    """Both hands moving smoothly between two in-limit poses; the left absent in frames 4-6."""
    generator = torch.Generator().manual_seed(3)
    tracks = {}
    for side, hand in hands.items():
        ends = hand.project_to_limits(torch.randn(2, 48, generator=generator) * 0.3).detach().double().numpy()
        t = np.linspace(0, 1, FRAMES)[:, None]
        pose = (1 - t) * ends[0] + t * ends[1]
        trans = np.array([0.0 if side == "right" else 0.15, 0.0, 0.0]) + t * np.array([0.0, 0.05, 0.0])
        shape = np.tile(hand.asset.shape_space.default, (FRAMES, 1))
        present = np.ones(FRAMES, bool)
        if side == "left":
            present[4:7] = False
        tracks[side] = HandTrack(pose, shape, trans, present)
    return TwoHandSequence(30.0, tracks, "test clip")


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_a_sequence_round_trips(tmp_path, sequence, suffix):
    path = write_sequence(tmp_path / f"clip{suffix}", sequence)
    back = read_sequence(path)
    assert back.fps == 30.0 and back.source == "test clip" and back.frames == FRAMES
    for side, track in sequence.tracks.items():
        got = back.tracks[side]
        assert np.array_equal(got.present, track.present)
        keep = track.present
        assert np.array_equal(got.pose[keep], track.pose[keep]) and np.array_equal(got.trans[keep], track.trans[keep])
        assert np.array_equal(got.shape[keep], track.shape[keep])
    if suffix == ".json":
        frames = json.loads(path.read_text())["hands"]["left"]["frames"]
        assert frames[4] is None and frames[3] is not None


def test_bad_sequence_files_are_one_line_errors(tmp_path, sequence):
    good = json.loads(write_sequence(tmp_path / "clip.json", sequence).read_text())
    cases = [({**good, "format": "other"}, "not a cgen-tool sequence"),
             ({**good, "fps": 0}, "fps must be above 0"),
             ({**good, "hands": {"middle": good["hands"]["right"]}}, "hands are 'right' and 'left'"),
             ({**good, "hands": {"right": {"frames": [None, None]}}}, "absent in every frame")]
    broken = json.loads(json.dumps(good))
    broken["hands"]["right"]["frames"][2]["pose"] = [0.0] * 47
    cases.append((broken, "frame 2: pose must have 48 values"))
    broken = json.loads(json.dumps(good))
    broken["hands"]["left"]["frames"] = broken["hands"]["left"]["frames"][:5]
    cases.append((broken, "same number of frames"))
    for k, (document, needle) in enumerate(cases):
        path = tmp_path / f"bad{k}.json"
        path.write_text(json.dumps(document))
        with pytest.raises(CgenError, match=needle) as info:
            read_sequence(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(CgenError, match="not a readable .npz sequence"):
        read_sequence(tmp_path / "junk.npz")
    with pytest.raises(CgenError, match="written as .json or .npz"):
        write_sequence(tmp_path / "clip.txt", sequence)


def _skinned(stage: Usd.Stage, side: str, time: float) -> np.ndarray:
    return skinned_points(stage, f"/Root/{side.capitalize()}Hand", time)


def test_the_sequence_stage_validates_and_skins_both_hands_frame_by_frame(tmp_path, sequence, hands):
    from cgen_tool.measure.touch import sequence_contacts

    contacts = sequence_contacts(sequence, hands.__getitem__)
    path = export_sequence_stage(tmp_path / "clip.usda", sequence, hands, "houdini", naming="mixamo",
                                 contacts=contacts)
    stage = Usd.Stage.Open(str(path))
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = [r.GetMessage() for r in UsdValidation.ValidationContext(validators).Validate(stage)
              if r.GetType() == UsdValidation.ValidationErrorType.Error]
    assert errors == []
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (1, FRAMES, 30.0)
    assert stage.GetRootLayer().customLayerData["cgen"]["frames"] == FRAMES
    for side, hand in hands.items():
        track = sequence.tracks[side]
        for k in (0, FRAMES // 2 + 1 if side == "left" else FRAMES // 2, FRAMES - 1):
            t = lambda a: torch.as_tensor(a, dtype=hand.dtype)[None]  # noqa: E731
            expected = hand.skin(t(track.pose[k]), t(track.shape[k]), t(track.trans[k])).vertices[0].double().numpy()
            assert np.abs(_skinned(stage, side, 1 + k) - expected).max() < MM, (side, k)
    left = UsdGeom.Imageable(stage.GetPrimAtPath("/Root/LeftHand"))
    assert [left.ComputeVisibility(1 + k) for k in (3, 4, 6, 7)] == ["inherited", "invisible", "invisible", "inherited"]
    assert UsdSkel.Skeleton(stage.GetPrimAtPath("/Root/RightHand/RightSkeleton")).GetJointNamesAttr().Get()[0] == "RightHand"
    contact = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Root/RightHand/RightHandMesh")).GetPrimvar("contact")
    for k in (0, FRAMES // 2, FRAMES - 1):
        np.testing.assert_allclose(contact.Get(1 + k), contacts["right"][k], atol=6e-4)


def test_trim_and_mirror(sequence, hands):
    from cgen_tool.core.sequence import mirrored, trimmed

    part = trimmed(sequence, 4, 7)                                   # the left hand is absent there
    assert part.frames == 3 and set(part.tracks) == {"right"}
    assert np.array_equal(part.tracks["right"].pose, sequence.tracks["right"].pose[4:7])
    with pytest.raises(CgenError, match="select none"):
        trimmed(sequence, 20, 30)
    flipped = mirrored(sequence)
    assert set(flipped.tracks) == {"right", "left"}
    right, left = sequence.tracks["right"], flipped.tracks["left"]
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)[None]     # noqa: E731
    for k in (0, 5, FRAMES - 1):
        original = hands["right"].skin(t(right.pose[k]), t(right.shape[k]), t(right.trans[k])).vertices[0].numpy()
        reflected = hands["left"].skin(t(left.pose[k]), t(left.shape[k]), t(left.trans[k])).vertices[0].numpy()
        assert np.abs(reflected - original * [1.0, 1.0, -1.0]).max() < 1e-5    # the mirror image, vertex for vertex
    assert np.array_equal(flipped.tracks["right"].present, sequence.tracks["left"].present)


def test_retime_slerps_between_frames_and_keeps_the_old_ones(sequence, hands):
    from cgen_tool.core.rotations import axis_angle_to_matrix
    from cgen_tool.core.sequence import retimed

    right = sequence.tracks["right"]
    double = retimed(sequence, 60.0)                               # 30 -> 60 fps: 2n - 1 frames, same duration
    assert double.fps == 60.0 and double.frames == 2 * FRAMES - 1
    fast = double.tracks["right"]
    assert np.allclose(fast.pose[::2], right.pose, atol=1e-6) and np.allclose(fast.trans[::2], right.trans)
    # between two frames every joint turns half way: the midpoint rotation R satisfies R0^T R = R^T R1
    rot = lambda pose: axis_angle_to_matrix(torch.as_tensor(pose.reshape(-1, 3)))  # noqa: E731
    r0, r1, mid = rot(right.pose[3]), rot(right.pose[4]), rot(fast.pose[7])
    assert torch.allclose(r0.transpose(-1, -2) @ mid, mid.transpose(-1, -2) @ r1, atol=1e-6)
    assert np.allclose(fast.trans[7], 0.5 * (right.trans[3] + right.trans[4]))
    # the left hand is absent in frames 4-6, so at 60 fps from 3.5 to 6.5
    left = double.tracks["left"].present
    assert not left[7:14].any() and left[6] and left[14]
    assert (double.tracks["left"].pose[~left] == 0).all()
    half = retimed(sequence, 15.0)                                 # every other frame
    assert half.frames == (FRAMES - 1) // 2 + 1
    assert np.allclose(half.tracks["right"].pose, right.pose[::2][:half.frames], atol=1e-6)
    same = retimed(sequence, 30.0)
    assert same.frames == FRAMES and np.allclose(same.tracks["right"].pose, right.pose, atol=1e-6)
    for bad in (0.0, float("nan"), 5000.0):
        with pytest.raises(CgenError, match="fps"):
            retimed(sequence, bad)


def test_the_sequence_command_trims_mirrors_and_writes(monkeypatch, capsys, tmp_path, sequence):
    from cli_run import assert_one_line_error, run_cli

    source = write_sequence(tmp_path / "clip.npz", sequence)
    code, out, err = run_cli(monkeypatch, capsys, "sequence", str(source), "--frames", "2:10", "--mirror",
                             "--out", str(tmp_path / "edited.json"), "--stage", str(tmp_path / "clip.usdc"))
    assert code == 0, err
    edited = read_sequence(tmp_path / "edited.json")
    assert edited.frames == 8 and np.array_equal(edited.tracks["right"].present, sequence.tracks["left"].present[2:10])
    stage = Usd.Stage.Open(str(tmp_path / "clip.usdc"))
    assert stage.GetEndTimeCode() == 8 and stage.GetPrimAtPath("/Root/LeftHand").IsValid()
    assert "8 frames at 30 fps" in out
    code, out, err = run_cli(monkeypatch, capsys, "sequence", str(source), "--fps", "60", "--out",
                             str(tmp_path / "smooth.npz"))
    assert code == 0, err
    assert read_sequence(tmp_path / "smooth.npz").frames == 2 * FRAMES - 1 and "at 60 fps" in out
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(source), "--frames", "a:b", "--out",
                           str(tmp_path / "x.json"))
    assert_one_line_error(code, err, "--frames 'a:b'")
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(source))
    assert_one_line_error(code, err, "nothing to write")
