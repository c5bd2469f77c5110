"""`cgen-tool interhand-import` on a small joint_3d.json the test writes in InterHand2.6M's
layout (millimetres, 42 joints in InterHand's order): both hands come back fitted within
5 mm, absent where their joints are invalid, in the world or a camera's frame; bad files
are one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cli_run import assert_one_line_error, run_cli

from cgen_tool.core.sequence import read_sequence
from cgen_tool.hand.model import HandModel
from cgen_tool.synth.interhand import INTERHAND_TO_MANO

FRAMES = (0, 1, 2, 4, 5, 6)          # frame 3 is missing, as captures skip frames


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Annotations with capture 7: two hands moving apart; the left hand's joints invalid in frame 2."""
    root = tmp_path_factory.mktemp("annotations")
    (root / "val").mkdir()
    generator = torch.Generator().manual_seed(2)
    truth, records = {}, {}
    for side, offset in (("right", np.zeros(3)), ("left", np.array([0.0, 0.0, 0.12]))):
        hand = HandModel.builtin(side)
        ends = hand.project_to_limits(torch.randn(2, 48, generator=generator) * 0.3)
        t = torch.linspace(0, 1, len(FRAMES))[:, None]
        pose = hand.project_to_limits((1 - t) * ends[0] + t * ends[1])
        trans = torch.as_tensor(offset, dtype=hand.dtype) + t * torch.tensor([0.0, 0.03, 0.0])
        with torch.no_grad():
            truth[side] = hand.skin(pose, None, trans).keypoints.double().numpy()     # [F, 21, 3] MANO order
    for row, index in enumerate(FRAMES):
        world, valid = np.zeros((42, 3)), np.ones(42)
        for side, base in (("right", 0), ("left", 21)):
            for mano, interhand in enumerate(INTERHAND_TO_MANO):
                world[base + interhand] = truth[side][row, mano] * 1000.0            # millimetres
        if index == 2:
            valid[21:] = 0
        records[str(index)] = {"world_coord": world.tolist(), "joint_valid": valid[:, None].tolist(),
                               "hand_type": "interacting", "hand_type_valid": 1}
    (root / "val" / "InterHand2.6M_val_joint_3d.json").write_text(json.dumps({"7": records}))
    camera = {"7": {"campos": {"400": [100.0, 0.0, 0.0]}, "camrot": {"400": np.eye(3)[[1, 2, 0]].tolist()},
                    "focal": {"400": [1000, 1000]}, "princpt": {"400": [160, 120]}}}
    (root / "val" / "InterHand2.6M_val_camera.json").write_text(json.dumps(camera))
    return root, truth


def fitted_keypoints(clip, side: str) -> np.ndarray:
    hand = HandModel.builtin(side)
    track = clip.tracks[side]
    t = lambda a: torch.as_tensor(a, dtype=hand.dtype)  # noqa: E731
    with torch.no_grad():
        return hand.skin(t(track.pose), t(track.shape), t(track.trans)).keypoints.double().numpy()


def test_both_hands_come_back_fitted_and_absent_where_invalid(monkeypatch, capsys, tmp_path, capture):
    root, truth = capture
    code, out, err = run_cli(monkeypatch, capsys, "interhand-import", str(root), "--split", "val", "--capture", "7",
                             "--out", str(tmp_path / "clip.npz"), "--stage", str(tmp_path / "clip.usda"))
    assert code == 0, err
    clip = read_sequence(tmp_path / "clip.npz")
    assert clip.frames == len(FRAMES) and clip.fps == 30.0 and "capture 7" in clip.source
    assert clip.tracks["left"].present.tolist() == [True, True, False, True, True, True]
    for side in ("right", "left"):
        present = clip.tracks[side].present
        error = np.linalg.norm(fitted_keypoints(clip, side)[present] - truth[side][present], axis=-1).mean()
        assert error < 0.005, (side, error)
    assert "mean joint error" in out and (tmp_path / "clip.usda").exists()


def test_frames_and_a_camera_frame(monkeypatch, capsys, tmp_path, capture):
    root, truth = capture
    code, _, err = run_cli(monkeypatch, capsys, "interhand-import", str(root), "--capture", "7", "--frames", "4:",
                           "--camera", "400", "--out", str(tmp_path / "clip.json"))
    assert code == 0, err
    clip = read_sequence(tmp_path / "clip.json")
    assert clip.frames == 3
    rotation = np.eye(3)[[1, 2, 0]]
    expected = (truth["right"][3:] - [0.1, 0.0, 0.0]) @ rotation.T                 # R (X - campos)
    assert np.linalg.norm(fitted_keypoints(clip, "right") - expected, axis=-1).mean() < 0.005


def test_bad_annotations_are_one_line_errors(monkeypatch, capsys, tmp_path, capture):
    root, _ = capture
    cases = [(["--capture", "9"], "no capture 9"), (["--capture", "7", "--frames", "50:60"], "no frame in 50:60"),
             (["--capture", "7", "--split", "test"], "InterHand2.6M_test_joint_3d.json: not found"),
             (["--capture", "7", "--camera", "999"], "no camera 999")]
    for extra, needle in cases:
        code, _, err = run_cli(monkeypatch, capsys, "interhand-import", str(root), *extra, "--out",
                               str(tmp_path / "x.json"))
        assert_one_line_error(code, err, needle)
    metres = tmp_path / "metres"
    (metres / "val").mkdir(parents=True)
    document = json.loads((root / "val" / "InterHand2.6M_val_joint_3d.json").read_text())
    for record in document["7"].values():
        record["world_coord"] = (np.array(record["world_coord"]) / 1000.0).tolist()
    (metres / "val" / "InterHand2.6M_val_joint_3d.json").write_text(json.dumps(document))
    code, _, err = run_cli(monkeypatch, capsys, "interhand-import", str(metres), "--capture", "7", "--out",
                           str(tmp_path / "x.json"))
    assert_one_line_error(code, err, "look like metres")
    assert not (tmp_path / "x.json").exists()


def test_touching_frames_become_a_grasp_dataset_that_maps_reads(monkeypatch, capsys, tmp_path):
    """--as-dataset: each touching frame gives two objects (each hand the other's), and `maps`
    turns them into contact maps that are in contact where the holding hand touches."""
    from two_hand_clips import pressed_hands, write_interhand_joints

    from cgen_tool.hand.model import hands_by_side
    from cgen_tool.learn.maps_build import read_object_grasps

    write_interhand_joints(pressed_hands(9, 6.0, facing="backs"), hands_by_side(HandModel.builtin("right")),
                           tmp_path / "annotations")
    code, out, err = run_cli(monkeypatch, capsys, "interhand-import", str(tmp_path / "annotations"), "--capture", "0",
                             "--out", str(tmp_path / "clip.npz"), "--as-dataset", str(tmp_path / "data"),
                             "--dataset-every", "2")
    assert code == 0, err
    objects = list(read_object_grasps(tmp_path / "data"))
    touching = int(out.split(" of ")[-1].split(" frames where")[0])
    assert touching >= 3 and len(objects) == 2 * len(range(0, touching, 2)), out
    assert {name.rsplit("_", 2)[-2] for name, *_ in objects} == {"left", "right"}
    for name, points, normals, params in objects:
        assert points.shape == (2048, 3) and params.shape == (1, 48 + 6 + 3)
        assert np.abs(0.5 * (points.min(0) + points.max(0))).max() < 0.01      # centred on the object hand
    code, _, err = run_cli(monkeypatch, capsys, "maps", str(tmp_path / "data"), "--out", str(tmp_path / "maps.npz"))
    assert code == 0, err
    with np.load(tmp_path / "maps.npz") as cache:
        contact = cache["contact"]
        assert len(contact) == len(objects) and (contact.max(1) > 0.5).all()
