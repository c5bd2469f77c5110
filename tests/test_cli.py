"""End-to-end through the command line: outputs read back, bad input as one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from cli_run import assert_one_line_error, run_cli
from PIL import Image

from cgen_tool import __version__


def test_version(monkeypatch, capsys):
    code, out, _ = run_cli(monkeypatch, capsys, "--version")
    assert code == 0 and __version__ in out


def test_every_command_has_help(monkeypatch, capsys):
    for command in ("hand", "demo"):
        code, out, _ = run_cli(monkeypatch, capsys, command, "--help")
        assert code == 0 and "Usage:" in out and "--out" in out


def test_hand_writes_meshes_and_preview(monkeypatch, capsys, tmp_path):
    code, out, err = run_cli(monkeypatch, capsys, "hand", "--pose", "fist", "--side", "left", "--out", str(tmp_path))
    assert code == 0, err
    for suffix in ("obj", "ply", "glb"):
        mesh = trimesh.load(tmp_path / f"hand_left_fist.{suffix}", force="mesh", process=False)
        assert len(mesh.vertices) == 1610
        # a left hand: the thumb (on +z for the left hand) is beside the fingers, the fist is compact
        assert np.ptp(mesh.vertices, axis=0).max() < 0.14
    image = np.asarray(Image.open(tmp_path / "hand_left_fist.png").convert("RGB"))
    assert image.shape[0] == 480 and (image < 200).any(axis=-1).mean() > 0.05  # the hand is visible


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
    ({"pose": ["a"] * 48}, "pose (MANO layout) must be numbers"),
    ({"joints": [1, 2]}, "joints must map joint names"),
    ({"joints": {"index1": "bent"}}, "joint 'index1' (degrees) must be numbers"),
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
