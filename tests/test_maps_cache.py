"""Synthesised grasp parameters -> the CVAE's maps cache, split by object."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from cli_run import assert_one_line_error, run_cli

from cgen_tool.hand.model import HandModel
from cgen_tool.learn.maps_build import build_maps_cache, validation_count
from cgen_tool.hand.presets import load_pose
from cgen_tool.learn.training import MapsCache
from cgen_tool.measure.physics import HOLD_LIMIT_CM
from cgen_tool.synth.hold_labels import write_labels


def write_box_dataset(folder, hand: HandModel) -> None:
    """Four box objects, each with a relaxed hand resting on it and the same hand 30 cm away."""
    pose = load_pose("relaxed", hand)[0].numpy()
    palm = hand.skin(load_pose("relaxed", hand)).vertices[0].numpy()[hand.part_labels.numpy() == 0]
    for k in range(4):
        box = trimesh.creation.box([0.05, 0.03, 0.05])
        box.apply_translation([palm[:, 0].mean(), palm[:, 1].min() - 0.015, palm[:, 2].mean()])
        points, face = trimesh.sample.sample_surface(box, 512, seed=k)
        near = np.concatenate([pose, hand.default_shape()[0].numpy(), [0.0, 0.0, 0.0]])
        far = np.concatenate([pose, hand.default_shape()[0].numpy(), [0.0, 0.3, 0.0]])
        np.savez(folder / f"obj{k}.npz", points=points.astype(np.float32),
                 normals=box.face_normals[face].astype(np.float32), params=np.stack([near, far]),
                 templates=np.array(["a", "b"]), name=f"obj{k}")


def test_cache_holds_the_grasps_maps(tmp_path):
    hand = HandModel.builtin("right")
    write_box_dataset(tmp_path, hand)
    cache = build_maps_cache(tmp_path, tmp_path / "cache.npz", val_fraction=0.25)
    assert len(cache) == 8 and cache.n_points == 512
    assert set(cache.object_id[cache.split == "val"].tolist()).isdisjoint(cache.object_id[cache.split == "train"].tolist())
    assert (cache.split == "val").sum() == 2
    near, far = cache.contact[0::2], cache.contact[1::2]
    assert near.max() > 0.9 and (near > 0.5).mean() > 0.05   # the palm rests on the box
    assert far.max() < 0.05                                   # 30 cm away: no contact
    # the boxes sit under the palm, centimetres off the origin; the cache holds them centred
    with np.load(tmp_path / "obj0.npz") as raw:
        assert np.linalg.norm(0.5 * (raw["points"].min(0) + raw["points"].max(0))) > 0.03
    centres = 0.5 * (cache.points.min(1) + cache.points.max(1))
    assert np.abs(centres).max() < 1e-6
    reloaded = MapsCache.load(tmp_path / "cache.npz")
    np.testing.assert_allclose(reloaded.contact, cache.contact, atol=1e-3)


def test_maps_command_writes_the_cache_train_reads(tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    data.mkdir()
    write_box_dataset(data, HandModel.builtin("right"))
    code, out, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "maps.npz"),
                             "--val-fraction", "0.25")
    assert code == 0, err
    assert "8 grasps on 4 objects (2 of them on held-out objects)" in out
    cache = MapsCache.load(tmp_path / "maps.npz")
    assert len(cache) == 8 and (cache.split == "val").sum() == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    code, out, err = run_cli(monkeypatch, capsys, "maps", str(empty), "--out", str(tmp_path / "none.npz"))
    assert_one_line_error(code, err, "no synthesised objects")
    assert not (tmp_path / "none.npz").exists()


@pytest.mark.parametrize("n_objects, fraction, expected", [
    (4, 0.25, 1), (40, 0.1, 4), (3, 0.01, 1), (2, 0.5, 1), (1, 0.1, 0), (10, 0.0, 0)])
def test_validation_count_holds_out_some_but_never_all(n_objects, fraction, expected):
    assert validation_count(n_objects, fraction) == expected


def test_a_single_object_dataset_still_trains(tmp_path):
    hand = HandModel.builtin("right")
    write_box_dataset(tmp_path, hand)
    for k in range(1, 4):
        (tmp_path / f"obj{k}.npz").unlink()
    cache = build_maps_cache(tmp_path, tmp_path / "cache.npz", val_fraction=0.1)
    assert (cache.split == "train").all() and len(cache) == 2


@pytest.mark.parametrize("case, needle", [
    ("foreign", "maps.npz: not an object file of a grasp dataset (no name, normals, params)"),
    ("truncated", "obj0.npz: cannot read this object file"),
    ("no_grasps", "no object in this dataset has any grasps"),
])
def test_bad_dataset_folders_fail_in_one_line(tmp_path, monkeypatch, capsys, case, needle):
    data = tmp_path / "data"
    data.mkdir()
    write_box_dataset(data, HandModel.builtin("right"))
    if case == "foreign":   # an earlier run's output written into the dataset folder
        np.savez(data / "maps.npz", points=np.zeros((1, 4, 3)))
    elif case == "truncated":
        (data / "obj0.npz").write_bytes((data / "obj0.npz").read_bytes()[:200])
    else:
        for path in data.glob("*.npz"):
            with np.load(path) as d:
                arrays = dict(d)
            np.savez(path, **{**arrays, "params": arrays["params"][:0]})
    code, _, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "maps.npz"))
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "maps.npz").exists()


def test_hold_labels_keep_only_the_grasps_held_every_way(tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    data.mkdir()
    write_box_dataset(data, HandModel.builtin("right"))     # each object: the resting hand, then the far one
    held, fell = np.full(6, 0.1), np.full(6, 10.0)
    one_way = np.array([0.1, 0.1, 0.1, 0.1, 0.1, HOLD_LIMIT_CM])   # moved the limit along one direction
    labels = tmp_path / "labels"
    write_labels(labels, {"obj0": np.stack([held, fell]), "obj1": np.stack([one_way, held])})
    write_labels(labels, {"obj2": np.stack([fell, one_way])})        # obj3 has no labels
    code, out, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "maps.npz"),
                             "--val-fraction", "0.25", "--hold-labels", str(labels))
    assert code == 0, err
    assert "the filter keeps 2 of the 6 grasps it marks; 1 object without an entry left out" in out
    assert "2 grasps on 2 objects" in out
    cache = MapsCache.load(tmp_path / "maps.npz")
    assert len(cache) == 2 and sorted(cache.object_id.tolist()) == [0, 1]
    first, second = cache.contact[cache.object_id == 0][0], cache.contact[cache.object_id == 1][0]
    assert first.max() > 0.9      # obj0 kept its resting hand
    assert second.max() < 0.05    # obj1 kept its far hand, the only one it labels held every way

    write_labels(labels, {"obj3": np.stack([held, held, held])})      # a third grasp the dataset lacks
    code, _, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "bad.npz"),
                           "--hold-labels", str(labels))
    assert_one_line_error(code, err, "obj3: 2 grasps, but the filter has 3")
    assert not (tmp_path / "bad.npz").exists()
    (tmp_path / "no_labels").mkdir()
    code, _, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "bad.npz"),
                           "--hold-labels", str(tmp_path / "no_labels"))
    assert_one_line_error(code, err, "no hold-label shards")
    write_labels(labels, {name: np.stack([fell, fell]) for name in ("obj0", "obj1", "obj3")})  # later shards win
    code, _, err = run_cli(monkeypatch, capsys, "maps", str(data), "--out", str(tmp_path / "bad.npz"),
                           "--hold-labels", str(labels))
    assert_one_line_error(code, err, "the filter keeps no grasp of this dataset")
