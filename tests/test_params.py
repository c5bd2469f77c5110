"""Grasp parameter files: exact round trip, and one-line errors for every kind of bad file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import Grasp
from exporters.params import FORMAT, read_extra, read_params, write_params


@pytest.fixture
def grasps() -> list[Grasp]:
    rng = np.random.default_rng(3)
    return [
        Grasp("right", rng.normal(0, 0.4, 48), rng.uniform(0, 1, 6), rng.normal(0, 0.1, 3),
              scores={"penetration_cm3": 0.8, "contact": 1.0}),
        Grasp("left", rng.normal(0, 0.4, 48), np.zeros(10), rng.normal(0, 0.1, 3), hand="mano",
              scores={"displacement_cm": math.nan}),
    ]


def _document(grasps: list[Grasp]) -> dict:
    return {"format": FORMAT, "version": 1, "layout": "mano", "grasps": [
        {"side": g.side, "hand": g.hand, "pose": g.pose.tolist(), "shape": g.shape.tolist(),
         "trans": g.trans.tolist(), "scores": {}} for g in grasps]}


def test_round_trip_is_exact(tmp_path, grasps):
    path = write_params(tmp_path / "grasps.json", grasps, extra={"object": "mug", "seed": 7})
    back = read_params(path)
    assert len(back) == len(grasps)
    for original, read in zip(grasps, back):
        assert (read.side, read.hand) == (original.side, original.hand)
        for field in ("pose", "shape", "trans"):
            assert np.array_equal(getattr(read, field), getattr(original, field)), field
        assert read.scores.keys() == original.scores.keys()
        for name, value in original.scores.items():
            assert read.scores[name] == value or (math.isnan(value) and math.isnan(read.scores[name]))
    assert read_extra(path) == {"object": "mug", "seed": 7}
    data = json.loads(path.read_text())            # strict JSON: NaN score written as null
    assert data["grasps"][1]["scores"]["displacement_cm"] is None
    assert (data["format"], data["version"], data["layout"]) == (FORMAT, 1, "mano")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grasps.json"]


def test_a_pair_shares_its_sample_number_and_comes_back_a_pair(tmp_path, grasps):
    rng = np.random.default_rng(4)
    right = Grasp("right", rng.normal(0, 0.4, 48), np.zeros(6), rng.normal(0, 0.1, 3), sample=5)
    left = Grasp("left", rng.normal(0, 0.4, 48), np.zeros(6), rng.normal(0, 0.1, 3), sample=5)
    path = write_params(tmp_path / "grasps.json", [grasps[0], right, left, grasps[1]])
    assert [r["sample"] for r in json.loads(path.read_text())["grasps"]] == [0, 1, 1, 2]   # one numbering
    back = read_params(path)
    assert [g.sample for g in back] == [None, 1, 1, None]
    from cgen_tool.core.types import sample_groups

    assert sample_groups(back) == [[0], [1, 2], [3]]
    # two hands of one side, or a left before its right, are not a pair
    assert sample_groups([Grasp("right", right.pose, right.shape, right.trans, sample=0)] * 2) == [[0], [1]]
    assert sample_groups([left, right]) == [[0], [1]]


def test_write_refuses_nan_pose_and_leaves_no_file(tmp_path, grasps):
    grasps[0].pose[5] = np.nan
    with pytest.raises(CgenError, match="grasp 0: pose contains NaN"):
        write_params(tmp_path / "grasps.json", grasps)
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_wrong_pose_length(tmp_path, grasps):
    grasps[1].pose = grasps[1].pose[:45]
    with pytest.raises(CgenError, match="grasp 1: pose must have 48 values"):
        write_params(tmp_path / "grasps.json", grasps)


def _mutations():
    """(description, change to a valid document or raw text, expected message fragment)."""
    def set_key(key, value):
        return lambda d: {**d, key: value}

    def set_grasp(key, value):
        def apply(d):
            d["grasps"][0][key] = value
            return d
        return apply

    return [
        ("wrong format", set_key("format", "something-else"), "not a cgen-tool grasp file"),
        ("newer version", set_key("version", 2), "version 2 is not supported"),
        ("other layout", set_key("layout", "smplx"), "layout 'smplx' is not supported"),
        ("grasps not a list", set_key("grasps", {}), "'grasps' must be a list"),
        ("short pose", set_grasp("pose", [0.0] * 45), "pose must have 48 values, got 45"),
        ("short trans", set_grasp("trans", [0.0, 1.0]), "trans must have 3 values, got 2"),
        ("non-numeric shape", set_grasp("shape", ["big"]), "shape must be a list of numbers"),
        ("bad side", set_grasp("side", "middle"), "side must be 'right' or 'left'"),
        ("bad score", set_grasp("scores", {"contact": "yes"}), "score 'contact' must be a number"),
    ]


@pytest.mark.parametrize("name,mutate,message", _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_documents_give_one_line_errors(tmp_path, grasps, name, mutate, message):
    path = tmp_path / "grasps.json"
    path.write_text(json.dumps(mutate(_document(grasps))))
    with pytest.raises(CgenError, match=message) as info:
        read_params(path)
    assert "\n" not in str(info.value)


def test_nan_in_file_is_refused(tmp_path, grasps):
    path = tmp_path / "grasps.json"
    path.write_text(json.dumps(_document(grasps)).replace(str(grasps[0].trans[1]), "NaN", 1))
    with pytest.raises(CgenError, match="grasp 0: trans contains NaN"):
        read_params(path)


@pytest.mark.parametrize("content,message", [
    (None, "not found"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "must hold a JSON object"),
], ids=["missing", "not-json", "not-an-object"])
def test_unreadable_files(tmp_path, content, message):
    path = tmp_path / "grasps.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(CgenError, match=message):
        read_params(path)


def test_a_folder_is_not_a_grasp_file(tmp_path):
    with pytest.raises(CgenError, match="is a folder, not a grasp parameters file"):
        read_params(tmp_path)
