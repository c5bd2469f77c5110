"""An object's results folder is replaced whole or kept whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import load_pose
from cgen_tool.results.folder import ExportOptions, write_object_results
from exporters.params import read_params

NO_PREVIEWS = ExportOptions(previews=False)


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HandModel.builtin("right")


def box_and_grasps(hand: HandModel, n: int) -> tuple[ObjectMesh, list[Grasp]]:
    box = trimesh.creation.box([0.05, 0.03, 0.05])
    pose = load_pose("relaxed", hand)[0].numpy().astype(np.float64)
    shape = hand.default_shape()[0].numpy()
    grasps = [Grasp("right", pose, shape, np.array([0.0, 0.1 * k, 0.0])) for k in range(n)]
    return ObjectMesh("box", box.vertices, box.faces), grasps


def hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def test_a_second_write_replaces_the_folder(tmp_path, hand):
    obj, grasps = box_and_grasps(hand, 3)
    folder = write_object_results(tmp_path, "box", obj, grasps, lambda side: hand, NO_PREVIEWS)
    assert len(read_params(folder / "grasps.json")) == 3 and (folder / "hand_002.obj").exists()
    folder = write_object_results(tmp_path, "box", obj, grasps[:1], lambda side: hand, NO_PREVIEWS)
    assert len(read_params(folder / "grasps.json")) == 1
    assert not (folder / "hand_002.obj").exists()          # nothing of the old folder is mixed in
    assert hidden(tmp_path) == []


def test_an_interrupted_replacement_keeps_the_old_folder(tmp_path, hand, monkeypatch):
    obj, grasps = box_and_grasps(hand, 3)
    write_object_results(tmp_path, "box", obj, grasps, lambda side: hand, NO_PREVIEWS)
    rename = Path.rename

    def interrupted(self, target):
        if self.name.endswith(".partial"):                  # the new folder taking the final name
            raise KeyboardInterrupt
        return rename(self, target)

    monkeypatch.setattr(Path, "rename", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_object_results(tmp_path, "box", obj, grasps[:1], lambda side: hand, NO_PREVIEWS)
    assert len(read_params(tmp_path / "box" / "grasps.json")) == 3
    assert (tmp_path / "box" / "hand_002.obj").exists()
    assert hidden(tmp_path) == []
