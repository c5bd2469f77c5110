"""End-to-end through the command line: outputs read back, bad input as one-line errors."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest
import trimesh
from cli_run import assert_one_line_error, run_cli
from PIL import Image
from pxr import Usd, UsdSkel

from cgen_tool import __version__
from cgen_tool.app.operators import demo as demo_operator
from cgen_tool.app.cli import cli
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import load_pose
from exporters.params import read_params


def test_version(monkeypatch, capsys):
    code, out, _ = run_cli(monkeypatch, capsys, "--version")
    assert code == 0 and __version__ in out


def test_every_command_has_help(monkeypatch, capsys):
    names = cli.list_commands(click.Context(cli))
    assert len(names) >= 10 and {"generate", "batch", "eval", "synth", "train"} <= set(names)
    for name in names:
        code, out, _ = run_cli(monkeypatch, capsys, name, "--help")
        assert code == 0 and f"Usage: cgen-tool {name}" in out, name
        command = cli.get_command(click.Context(cli), name)
        options = [o for p in command.get_params(click.Context(command)) if isinstance(p, click.Option) for o in p.opts]
        assert "--help" in options and len(options) >= 2, name
        for option in options:
            assert option in out, (name, option)            # every option is documented


def test_hand_writes_meshes_and_preview(monkeypatch, capsys, tmp_path):
    code, out, err = run_cli(monkeypatch, capsys, "hand", "--pose", "fist", "--side", "left", "--out", str(tmp_path))
    assert code == 0, err
    left = HandModel.builtin("left")
    left_fist = left.skin(load_pose("fist", left)).vertices[0].numpy()
    right = HandModel.builtin("right")
    assert np.abs(right.skin(load_pose("fist", right)).vertices[0].numpy() - left_fist).max() > 0.02
    for suffix in ("obj", "ply", "glb"):
        mesh = trimesh.load(tmp_path / f"hand_left_fist.{suffix}", force="mesh", process=False)
        np.testing.assert_allclose(mesh.vertices, left_fist, atol=1e-5)   # the left hand, not a right one
    image = np.asarray(Image.open(tmp_path / "hand_left_fist.png").convert("RGB"))
    assert image.shape[0] == 480 and (image < 200).any(axis=-1).mean() > 0.05  # the hand is visible


def test_demo_writes_hands_and_a_generated_mug(monkeypatch, capsys, tmp_path):
    """What `make demo` runs on a fresh machine: the built-in hand, the shipped model, the mug
    (two grasps instead of eight, to keep the test short)."""
    monkeypatch.setattr(demo_operator, "demo_generate", functools.partial(demo_operator.demo_generate, samples=2))
    code, out, err = run_cli(monkeypatch, capsys, "demo", "--out", str(tmp_path))
    assert code == 0, err
    right = HandModel.builtin("right")
    fist = right.skin(load_pose("fist", right)).vertices[0].numpy()
    np.testing.assert_allclose(trimesh.load(tmp_path / "hand_right_fist.obj", process=False).vertices, fist, atol=1e-5)
    sheet = np.asarray(Image.open(tmp_path / "hands.png").convert("RGB"))
    assert sheet.shape[1] == 4 * 320 and sheet.shape[0] > 2 * 240          # 4 poses x 2 sides
    assert 0.05 < (sheet < 200).any(axis=-1).mean() < 0.9                  # hands drawn, not a blank
    mug = tmp_path / "mug"
    grasps = read_params(mug / "grasps.json")
    assert [g.side for g in grasps] == ["right", "left"]
    stage = Usd.Stage.Open(str(mug / "stage.usda"))
    skeletons = {p.GetPath().pathString for p in stage.TraverseAll() if p.IsA(UsdSkel.Skeleton)}
    assert skeletons == {"/Root/RightHand/RightSkeleton"}          # sample 0 is a right hand; the left one is off
    stage.GetPrimAtPath("/Root").GetVariantSet("sample").SetVariantSelection("sample_001")
    assert stage.GetPrimAtPath("/Root/LeftHand/LeftSkeleton").IsActive() and not stage.GetPrimAtPath("/Root/RightHand").IsActive()
    assert {"preview.png", "contact.png", "object.obj", "hand_001.obj"} <= {p.name for p in mug.iterdir()}


def test_pose_file_in_mano_layout(monkeypatch, capsys, tmp_path):
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"pose": [0.0] * 48}))
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", str(pose), "--format", "obj", "--no-preview",
                           "--out", str(tmp_path / "out"))
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["hand_right_pose.obj"]


@pytest.mark.parametrize("content, needle", [
    ({"pose": [0.0] * 45}, "48 values"),
    ({"pose": [float("nan")] * 48}, "NaN"),
    ({"joints": {"index7": [0, 0, 0]}}, "unknown joint"),
    ({"pose": ["a"] * 48}, "pose (MANO layout) must be a list of numbers"),
    ({"joints": [1, 2]}, "joints must map joint names"),
    ({"joints": {"index1": "bent"}}, "joint 'index1' (degrees) must be a list of numbers"),
    ({"joints": {"index1": [10, 0]}}, "joint 'index1' (degrees) must have 3 values, got 2"),
    ({"joints": {}, "global_rotation_deg": [0, 0]}, "global_rotation_deg must have 3 values, got 2"),
])
def test_bad_pose_files(monkeypatch, capsys, tmp_path, content, needle):
    pose = tmp_path / "bad.json"
    pose.write_text(json.dumps(content))
    out_dir = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", str(pose), "--out", str(out_dir))
    assert_one_line_error(code, err, "bad.json", needle)
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_corrupt_pose_file(monkeypatch, capsys, tmp_path):
    pose = tmp_path / "corrupt.json"
    pose.write_bytes(b"{\x00\xff not json")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", str(pose), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "corrupt.json")


def test_unknown_presets(monkeypatch, capsys, tmp_path):
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", "bogus", "--out", str(tmp_path))
    assert_one_line_error(code, err, "bogus", "fist")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--shape", "giant", "--out", str(tmp_path))
    assert_one_line_error(code, err, "giant", "average")
    assert not any(tmp_path.iterdir())


def test_unwritable_output(monkeypatch, capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--out", str(blocker / "sub"))
    assert_one_line_error(code, err, "a_file")
    assert blocker.read_text() == "not a folder"


def test_mano_folder_errors(monkeypatch, capsys, tmp_path):
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--hand", "mano", "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "--mano-dir")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--hand", "mano", "--mano-dir", str(tmp_path / "nowhere"),
                           "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "nowhere")
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(b"\x80\x02garbage")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--hand", "mano", "--mano-dir", str(tmp_path),
                           "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "MANO_RIGHT.pkl")
    assert not (tmp_path / "o").exists()


def test_console_script_exit_code():
    """The installed entry point itself: a non-zero exit and no traceback on bad input."""
    exe = Path(sys.executable).with_name("cgen-tool")
    result = subprocess.run([str(exe), "hand", "--pose", "nope"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert result.stderr.startswith("error: ") and "Traceback" not in result.stderr
