"""`interhand-import --mano-dir`: NeuralAnnot MANO fits applied with the user's MANO, on a
synthetic MANO (``synthetic_mano``) and a MANO_NeuralAnnot.json the test writes.

The reference is MANO's forward model written out from its definition (``mano_forward``), fed
as the dataset's code feeds smplx's MANO layer (``flat_hand_mean=False``: the finger values are
offsets from ``hands_mean``; the left model's shapedirs fixed as the datasets' code does)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cli_run import assert_one_line_error, run_cli
from synthetic_mano import mano_forward, mano_left, write_mano

from cgen_tool.core.sequence import read_sequence
from cgen_tool.hand.mano import load_mano_asset
from cgen_tool.hand.model import HandModel

FRAMES = (0, 1, 2, 4, 5)              # frame 3 is missing, as captures skip frames
CAMPOS_MM = np.array([120.0, -40.0, 900.0])
CAMROT = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def mano_setup(tmp_path_factory, mano_data):
    """MANO files with a non-zero hands_mean (and MANO_LEFT.pkl with the released shapedirs
    flaw), and annotations of capture 3: both hands moving, the left one null in frame 2."""
    rng = np.random.default_rng(11)
    right = dict(mano_data, hands_mean=rng.normal(0, 0.2, 45))
    left = mano_left(right)
    left["hands_mean"] = (right["hands_mean"].reshape(15, 3) * np.array([1.0, -1.0, -1.0])).reshape(45)
    mano_dir = tmp_path_factory.mktemp("mano")
    write_mano(mano_dir / "MANO_RIGHT.pkl", right)
    write_mano(mano_dir / "MANO_LEFT.pkl", left)
    truth_models = {"right": right, "left": dict(mano_left(right, copy_shapedirs=False),
                                                 hands_mean=left["hands_mean"])}

    fits, truth = {}, {}
    for side, offset in (("right", [0.1, 0.9, 0.2]), ("left", [0.25, 0.95, 0.15])):
        pose = rng.normal(0, 0.3, (len(FRAMES), 48))
        shape = rng.normal(0, 1.0, (len(FRAMES), 10))                 # varies frame by frame, as NeuralAnnot's
        trans = np.array(offset) + rng.normal(0, 0.02, (len(FRAMES), 3))
        fits[side] = (pose, shape, trans)
        full = pose.copy()
        full[:, 3:] += truth_models[side]["hands_mean"]
        truth[side] = np.stack([mano_forward(truth_models[side], full[k], shape[k], trans[k])[0]
                                for k in range(len(FRAMES))])
    records = {}
    for row, index in enumerate(FRAMES):
        records[str(index)] = {side: None if (side == "left" and index == 2) else
                               {"pose": fits[side][0][row].tolist(), "shape": fits[side][1][row].tolist(),
                                "trans": fits[side][2][row].tolist()} for side in ("right", "left")}
    annotations = tmp_path_factory.mktemp("annotations")
    (annotations / "val").mkdir()
    (annotations / "val" / "InterHand2.6M_val_MANO_NeuralAnnot.json").write_text(json.dumps({"3": records}))
    camera = {"3": {"campos": {"410": CAMPOS_MM.tolist()}, "camrot": {"410": CAMROT.tolist()},
                    "focal": {"410": [1000, 1000]}, "princpt": {"410": [160, 120]}}}
    (annotations / "val" / "InterHand2.6M_val_camera.json").write_text(json.dumps(camera))
    return mano_dir, annotations, truth, records


def skinned(clip, mano_dir, side: str) -> np.ndarray:
    hand = HandModel(load_mano_asset(mano_dir, side), dtype=torch.float64)
    track = clip.tracks[side]
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        return hand.skin(t(track.pose), t(track.shape), t(track.trans)).vertices.numpy()


@pytest.mark.parametrize("camera", [None, "410"])
def test_the_fits_give_manos_own_vertices(monkeypatch, capsys, tmp_path, mano_setup, camera):
    mano_dir, annotations, truth, _ = mano_setup
    extra = ["--camera", camera] if camera else []
    code, out, err = run_cli(monkeypatch, capsys, "interhand-import", str(annotations), "--capture", "3",
                             "--mano-dir", str(mano_dir), "--out", str(tmp_path / "clip.npz"), *extra)
    assert code == 0, err
    clip = read_sequence(tmp_path / "clip.npz")
    assert clip.frames == len(FRAMES) and {t.hand for t in clip.tracks.values()} == {"mano"}
    assert clip.tracks["left"].present.tolist() == [True, True, False, True, True]
    assert "left hand: 4 of 5 frames" in out
    for side in ("right", "left"):
        present = clip.tracks[side].present
        expected = truth[side][present]
        if camera:
            expected = (expected - CAMPOS_MM * 1e-3) @ CAMROT.T
        ours = skinned(clip, mano_dir, side)[present][:, :expected.shape[1]]   # the wrist cap's centre is extra
        np.testing.assert_allclose(ours, expected, atol=1e-6, err_msg=side)


def test_a_sequence_posed_for_mano_needs_the_mano_folder_to_export(monkeypatch, capsys, tmp_path, mano_setup):
    mano_dir, annotations, _, _ = mano_setup
    assert run_cli(monkeypatch, capsys, "interhand-import", str(annotations), "--capture", "3", "--mano-dir",
                   str(mano_dir), "--out", str(tmp_path / "clip.json"))[0] == 0
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(tmp_path / "clip.json"), "--stage",
                           str(tmp_path / "clip.usda"))
    assert_one_line_error(code, err, "clip.json", "posed for MANO", "--mano-dir")
    code, _, err = run_cli(monkeypatch, capsys, "sequence", str(tmp_path / "clip.json"), "--mano-dir", str(mano_dir),
                           "--stage", str(tmp_path / "clip.usda"))
    assert code == 0, err
    from pxr import Usd

    stage = Usd.Stage.Open(str(tmp_path / "clip.usda"))
    assert stage.GetPrimAtPath("/Root/LeftHand/LeftHandMesh") and stage.GetEndTimeCode() == len(FRAMES)


@pytest.mark.parametrize("case", ["millimetres", "bad_pose", "all_null"])
def test_bad_fits_are_one_line_errors(monkeypatch, capsys, tmp_path, mano_setup, case):
    mano_dir, _, _, records = mano_setup
    records = json.loads(json.dumps(records))
    if case == "millimetres":
        for frame in records.values():
            for fit in frame.values():
                if fit:
                    fit["trans"] = [1000.0 * v for v in fit["trans"]]
        needle = "looks like millimetres"
    elif case == "bad_pose":
        records["1"]["right"]["pose"] = records["1"]["right"]["pose"][:40]
        needle = "frame 1 right: needs pose (48 values)"
    else:
        records = {k: {"right": None, "left": None} for k in records}
        needle = "every hand is null"
    (tmp_path / "val").mkdir()
    (tmp_path / "val" / "InterHand2.6M_val_MANO_NeuralAnnot.json").write_text(json.dumps({"3": records}))
    code, _, err = run_cli(monkeypatch, capsys, "interhand-import", str(tmp_path), "--capture", "3", "--mano-dir",
                           str(mano_dir), "--out", str(tmp_path / "clip.npz"))
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "clip.npz").exists()


def write_arctic(path, fits: dict) -> None:
    """A .mano.npy as ARCTIC saves it: ``np.save`` of a dict (a pickled object array)."""
    np.save(path, {side: {"rot": pose[:, :3], "pose": pose[:, 3:], "trans": trans, "shape": shape,
                          "fitting_err": np.zeros(len(pose))} for side, (pose, shape, trans) in fits.items()},
            allow_pickle=True)


def test_arctic_fits_give_manos_own_vertices(monkeypatch, capsys, tmp_path, mano_setup):
    mano_dir, _, truth, records = mano_setup
    frames = [str(f) for f in FRAMES if f != 2]      # frames where both hands were fitted
    fits = {side: tuple(np.array([records[f][side][key] for f in frames]) for key in ("pose", "shape", "trans"))
            for side in ("right", "left")}
    fits["left"][2][1] = np.nan                        # frame 1: the fit failed (its trans is NaN)
    write_arctic(tmp_path / "s01_box_grab_01.mano.npy", fits)
    code, out, err = run_cli(monkeypatch, capsys, "arctic-import", str(tmp_path / "s01_box_grab_01.mano.npy"),
                             "--mano-dir", str(mano_dir), "--out", str(tmp_path / "clip.npz"), "--fps", "60",
                             "--stage", str(tmp_path / "clip.usdc"))
    assert code == 0, err
    clip = read_sequence(tmp_path / "clip.npz")
    assert clip.fps == 60.0 and clip.frames == 4 and "left hand: 3 of 4 frames" in out
    assert clip.tracks["left"].present.tolist() == [True, False, True, True]
    rows = [FRAMES.index(int(f)) for f in frames]
    for side in ("right", "left"):
        present = clip.tracks[side].present
        expected = truth[side][rows][present]
        ours = skinned(clip, mano_dir, side)[present][:, :expected.shape[1]]
        np.testing.assert_allclose(ours, expected, atol=1e-6, err_msg=side)


class _RunsShell:
    def __reduce__(self):
        import os

        return os.system, ("true",)


@pytest.mark.parametrize("case", ["code", "not_a_dict", "short_pose", "millimetres"])
def test_bad_arctic_files_are_one_line_errors(monkeypatch, capsys, tmp_path, mano_setup, case):
    mano_dir = mano_setup[0]
    path = tmp_path / "seq.mano.npy"
    good = {"rot": np.zeros((3, 3)), "pose": np.zeros((3, 45)), "trans": np.full((3, 3), 0.5),
            "shape": np.zeros((3, 10))}
    content, needle = {
        "code": ({"right": _RunsShell()}, "refusing to unpickle posix.system"),
        "not_a_dict": (np.zeros(4), "expected a dict with 'right' and/or 'left'"),
        "short_pose": ({"right": dict(good, pose=np.zeros((3, 44)))}, "right pose must be numbers, 45 a frame"),
        "millimetres": ({"right": dict(good, trans=np.full((3, 3), 500.0))}, "looks like millimetres"),
    }[case]
    np.save(path, content, allow_pickle=True)
    code, _, err = run_cli(monkeypatch, capsys, "arctic-import", str(path), "--mano-dir", str(mano_dir),
                           "--out", str(tmp_path / "clip.npz"))
    assert_one_line_error(code, err, "seq.mano.npy", needle)
    assert not (tmp_path / "clip.npz").exists()
