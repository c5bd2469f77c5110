"""`hand-on-hand`: the other hand generated on a posed one, from a pose preset or a sequence's
frame; every generated hand touches the given one and stays out of it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from cli_run import assert_one_line_error, run_cli
from two_hand_clips import pressed_hands

from cgen_tool.core.sequence import write_sequence
from cgen_tool.core.types import Grasp
from cgen_tool.hand.model import HandModel
from cgen_tool.measure.metrics import hand_hand_penetration

FAST = ("-n", "2", "--preset", "fast", "--candidates", "1", "--no-previews", "--seed", "3")


def generated_pairs(folder):
    given = trimesh.load(folder / "object.obj", process=False, force="mesh")
    left = HandModel.builtin("left")
    out = []
    for record in json.loads((folder / "grasps.json").read_text())["grasps"]:
        assert record["side"] == "left"
        grasp = Grasp("left", np.array(record["pose"]), np.array(record["shape"]), np.array(record["trans"]))
        with torch.no_grad():
            vertices = left.skin_grasp(grasp).vertices[0].double().numpy()
        out.append(hand_hand_penetration(vertices, left.faces.numpy(), np.asarray(given.vertices),
                                         np.asarray(given.faces)))
    return np.asarray(given.vertices), out


def test_a_left_hand_on_a_posed_right_hand(monkeypatch, capsys, tmp_path):
    code, out, err = run_cli(monkeypatch, capsys, "hand-on-hand", "--side", "left", "--pose", "flat", *FAST,
                             "--out", str(tmp_path))
    assert code == 0, err
    folder = tmp_path / "right_hand_flat"
    assert (folder / "stage.usda").exists() and "wrote 2 grasps" in out
    _, pairs = generated_pairs(folder)
    assert len(pairs) == 2
    for pair in pairs:
        assert pair.touching(), pair
        assert pair.volume_cm3 < 1.5, pair
    # made by the shipped hand-on-hand model, not the object one
    provenance = json.loads((folder / "grasps.json").read_text())["extra"]["provenance"]
    assert provenance["model"]["file"] == "contactgen_hoh.pt"


def test_the_given_hand_is_the_sequences_hand_at_that_frame(monkeypatch, capsys, tmp_path):
    clip = pressed_hands(5, 0.0)
    write_sequence(tmp_path / "clip.npz", clip)
    code, _, err = run_cli(monkeypatch, capsys, "hand-on-hand", "--sequence",
                           str(tmp_path / "clip.npz"), "--frame", "3", "--side", "left", *FAST, "--out", str(tmp_path))
    assert code == 0, err
    given, pairs = generated_pairs(tmp_path / "clip_frame0003_right_hand")
    right, track = HandModel.builtin("right"), clip.tracks["right"]
    t = lambda a: torch.as_tensor(a[3], dtype=right.dtype)[None]  # noqa: E731
    with torch.no_grad():
        expected = right.skin(t(track.pose), t(track.shape), t(track.trans)).vertices[0].double().numpy()
    np.testing.assert_allclose(given, expected, atol=1e-6)
    assert all(p.touching() for p in pairs)


@pytest.mark.parametrize("case", ["both", "past_the_end", "absent"])
def test_bad_requests_are_one_line_errors(monkeypatch, capsys, tmp_path, case):
    clip = pressed_hands(4, 0.0)
    clip.tracks["right"].present[2] = False
    write_sequence(tmp_path / "clip.npz", clip)
    args, needle = {
        "both": (["--side", "both"], "--side names the hand to generate"),
        "past_the_end": (["--frame", "9", "--side", "left"], "--frame 9 is past its last frame (3)"),
        "absent": (["--frame", "2", "--side", "left"], "no right hand in frame 2"),
    }[case]
    code, _, err = run_cli(monkeypatch, capsys, "hand-on-hand", "--sequence", str(tmp_path / "clip.npz"), *args,
                           "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
