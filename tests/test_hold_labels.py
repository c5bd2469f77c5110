"""Hold labels of synthesised grasps: the six drops of each, stored in shards, resumed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cgen_tool.core.errors import CgenError
from cgen_tool.measure.physics import HOLD_LIMIT_CM
from cgen_tool.core.lock import output_lock
from cgen_tool.synth.checkpoint import read_checkpoint
from cgen_tool.synth.hold_labels import label_checkpoint, read_labels

TRAIN_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "synth-train"


def write_shard(folder: Path, header: dict, objects: list[dict]) -> None:
    """A synthesis checkpoint shard in the layout of :mod:`cgen_tool.synth.checkpoint`."""
    folder.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(folder / "part-0000.npz", header=np.array(json.dumps(header)),
                        names=np.array([o["name"] for o in objects], dtype=str),
                        records=np.array([json.dumps(o["record"]) for o in objects], dtype=str),
                        seeds=np.array([o["seed"] for o in objects], np.int64),
                        counts=np.array([len(o["params"]) for o in objects], np.int64),
                        params=np.concatenate([o["params"] for o in objects]).astype(np.float32),
                        templates=np.array([t for o in objects for t in o["templates"]], dtype=str),
                        scores=np.concatenate([o["scores"] for o in objects]).astype(np.float32))


def test_each_grasp_is_labelled_with_its_six_drops_and_a_second_run_resumes(tmp_path):
    header, saved = read_checkpoint(TRAIN_CHECKPOINT)
    sphere = next(o for o in saved if o["name"] == "sphere/0")
    far = sphere["params"][:1].copy()
    far[0, -3:] += (0.0, 0.5, 0.0)               # the first hand half a metre above the sphere
    sphere = {**sphere, "params": np.concatenate([sphere["params"], far]), "templates": sphere["templates"] + ["far"],
              "scores": np.concatenate([sphere["scores"], sphere["scores"][:1]])}
    cone = next(o for o in saved if o["name"].startswith("cone/") and 0 < len(o["params"]) <= 4)
    checkpoint = tmp_path / "synth"
    write_shard(checkpoint, header, [sphere, cone])
    labels_dir = tmp_path / "labels"

    assert label_checkpoint(checkpoint, labels_dir, workers=1, limit=1) == 1
    labels = read_labels(labels_dir)
    assert list(labels) == ["sphere/0"]
    drops = labels["sphere/0"]
    assert drops.shape == (len(sphere["params"]), 6) and np.isfinite(drops).all()
    # A hand with nothing to hold lets the sphere fall freely every way: 0.5 g t² = 10.4 cm in 35 steps.
    assert (drops[-1] > 9.0).all() and (drops[-1] < 11.0).all()
    # The -y column is the synthesiser's own drop test: most grasps reproduce its displacement
    # (the float32 checkpoint moves a few of them in a chaotic simulation).
    stored_y = sphere["scores"][:-1, header["score_names"].index("sim_displacement_cm")]
    assert np.mean(np.abs(drops[:-1, 0] - stored_y) < 0.05) >= 0.5
    assert (drops[:-1] < HOLD_LIMIT_CM).all(1).any()     # and some of the real grasps hold every way

    assert label_checkpoint(checkpoint, labels_dir, workers=1) == 1     # the cone, not the sphere again
    again = read_labels(labels_dir)
    assert sorted(again) == sorted(["sphere/0", cone["name"]]) and len(list(labels_dir.glob("part-*.npz"))) == 2
    np.testing.assert_array_equal(again["sphere/0"], drops)
    assert label_checkpoint(checkpoint, labels_dir, workers=1) == 0


def test_labels_refuse_a_two_hand_checkpoint_and_a_folder_without_one(tmp_path):
    header, saved = read_checkpoint(TRAIN_CHECKPOINT)
    two = {**header, "settings": {**header["settings"], "side": "two"}}
    write_shard(tmp_path / "two", two, [saved[0]])
    with pytest.raises(CgenError, match="one-hand grasps"):
        label_checkpoint(tmp_path / "two", tmp_path / "labels")
    with pytest.raises(CgenError, match="no synthesis checkpoint"):
        label_checkpoint(tmp_path / "empty", tmp_path / "labels")


def test_a_second_run_on_the_same_labels_is_refused_while_the_first_holds_them(tmp_path):
    header, saved = read_checkpoint(TRAIN_CHECKPOINT)
    write_shard(tmp_path / "synth", header, [next(o for o in saved if len(o["params"]))])
    with output_lock(tmp_path / "labels", inside=True):
        with pytest.raises(CgenError, match="in use"):
            label_checkpoint(tmp_path / "synth", tmp_path / "labels")
    assert read_labels(tmp_path / "labels") == {}
