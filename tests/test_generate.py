"""`cgen-tool generate` end to end with a small model trained here (quality is not the point:
the pipeline from an object file to a validated USD stage and in-limit hands is)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
import trimesh
from pxr import Usd, UsdSkel

from cgen_tool.cli import main
from cgen_tool.cvae import CVAEConfig
from cgen_tool.hand_model import HandModel
from cgen_tool.training import export_model, synthetic_cache, train
from exporters.params import read_params


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("model")
    result = train(synthetic_cache(32, 256), root / "run", CVAEConfig.tiny(), epochs=1, batch_size=8,
                   progress=False, log=lambda *_: None)
    return export_model(result["last"], root / "tiny.pt")


def run(monkeypatch, capsys, *args):
    monkeypatch.setattr(sys, "argv", ["cgen-tool", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code or 0
    return code, capsys.readouterr()


def test_generate_writes_a_stage_of_in_limit_hands(monkeypatch, capsys, tmp_path, tiny_model):
    obj = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48).export(obj)
    code, out = run(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "3",
                    "--side", "both", "--preset", "fast", "--out", str(tmp_path / "out"))
    assert code == 0, out.err
    folder = tmp_path / "out" / "can"
    grasps = read_params(folder / "grasps.json")
    assert [g.side for g in grasps].count("left") == 1 and len(grasps) == 3
    for g in grasps:
        hand = HandModel.builtin("right")
        pose = torch.as_tensor(g.pose if g.side == "right" else g.pose * np.tile([-1.0, -1.0, 1.0], 16),
                               dtype=torch.float32)[None]
        assert hand.limits.contains(hand.angles(pose), tol=1e-3).all()
    stage = Usd.Stage.Open(str(folder / "stage.usda"))
    assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]) == 2
    assert (folder / "preview.png").exists() and (folder / "contact.png").exists()


def test_generate_bad_inputs(monkeypatch, capsys, tmp_path, tiny_model):
    missing = tmp_path / "nope.obj"
    code, out = run(monkeypatch, capsys, "generate", str(missing), "--model", str(tiny_model), "--out", str(tmp_path / "o"))
    assert code == 1 and "nope.obj" in out.err and "Traceback" not in out.err
    obj = tmp_path / "box.obj"
    trimesh.creation.box([60.0, 40.0, 30.0]).export(obj)  # millimetres
    code, out = run(monkeypatch, capsys, "generate", str(obj), "--model", str(tmp_path / "none.pt"),
                    "--out", str(tmp_path / "o"))
    assert code == 1 and "none.pt" in out.err
    assert not (tmp_path / "o").exists()
