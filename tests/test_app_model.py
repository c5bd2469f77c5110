"""The desktop app's model, without a window: its actions run the registry's operators."""

import filecmp
import json
import time

import numpy as np
import pytest
import torch

from cgen_tool.app.desktop.model import AppModel, Settings
from cgen_tool.app.operators.edit import sample_list
from cgen_tool.app.registry import registry
from cgen_tool.core.errors import CgenError


@pytest.fixture(scope="module")
def mug_file(tmp_path_factory):
    from exporters.mesh import write_mesh

    from cgen_tool.objects.library import build_object, library

    mesh = build_object(next(s for s in library("val") if s.name == "pybullet/mug"))
    path = tmp_path_factory.mktemp("asset") / "mug.obj"
    write_mesh(path, mesh.vertices, mesh.faces)
    return path


@pytest.fixture(scope="module")
def generated(mug_file, tmp_path_factory):
    """A model that generated 3 samples on the mug, and its export of all of them."""
    root = tmp_path_factory.mktemp("app")
    model = AppModel(config=root / "config", work_dir=root / "work")
    assert model.open_object(mug_file, units="m")
    model.settings.samples, model.settings.preset, model.settings.candidates, model.settings.seed = 3, "fast", 1.0, 5
    assert model.generate()
    assert model.wait(600), model.message
    assert len(model.samples) == 3, model.message
    assert model.export(root / "exported")
    assert model.wait(600), model.message
    yield model, root
    model.close()


def test_an_app_export_writes_the_files_generate_writes_for_the_same_seed(generated, mug_file):
    model, root = generated
    registry()["generate"](object=mug_file, out=root / "cli", samples=3, preset="fast", candidates=1.0, seed=5,
                           units="m")
    app_dir, cli_dir = root / "exported" / "mug", root / "cli" / "mug"
    names = sorted(p.name for p in cli_dir.iterdir())
    assert names == sorted(p.name for p in app_dir.iterdir())
    assert {"stage.usda", "mug.usda", "grasps.json", "contact.png", "preview.png", "hand_002.obj"} <= set(names)
    match, mismatch, errors = filecmp.cmpfiles(cli_dir, app_dir, names, shallow=False)
    assert mismatch == [] and errors == [] and len(match) == len(names)
    assert model.message.startswith(f"wrote 3 grasps to {app_dir}")


def test_keep_discard_edits_and_the_region_undo_and_redo(generated):
    model, _ = generated
    model.select(1)
    model.mark("keep")
    model.mark("discard", 2)
    assert [s.mark for s in model.samples] == ["", "keep", "discard"]
    assert model.kept() == [1]
    before = model.samples[1].grasp.trans.copy()
    model.nudge([0.002, 0.0, -0.004])
    assert np.allclose(model.samples[1].grasp.trans - before, [0.002, 0.0, -0.004]) and model.samples[1].edited
    model.add_region_point(model.object.vertices[0])
    assert len(model.region) == 1
    for _ in range(4):
        model.undo()
    assert [s.mark for s in model.samples] == ["", "", ""] and not model.samples[1].edited and model.region == []
    assert np.array_equal(model.samples[1].grasp.trans, before)
    for _ in range(4):
        model.redo()
    assert [s.mark for s in model.samples] == ["", "keep", "discard"] and len(model.region) == 1
    assert not model.can_redo
    model.mark("keep")                      # the same mark again clears it
    assert model.samples[1].mark == "" and model.kept() == [0, 1]
    model.clear_region()
    model.step(1)
    assert model.selected == 2
    model.step(1)
    assert model.selected == 0


def test_a_finger_bends_only_inside_its_joint_limits_and_a_turn_keeps_the_wrist(generated):
    model, _ = generated
    model.select(0)
    hand = model.hand(model.samples[0].grasp.side)
    for _ in range(12):                     # far past the limit: clamped there
        model.bend("index", curl_rad=0.5)
    angles = hand.angles(torch.as_tensor(model.samples[0].grasp.pose, dtype=hand.dtype)[None])
    assert torch.allclose(hand.limits.clamp(angles), angles, atol=1e-5)   # pose round trip: float rounding
    assert float(angles[0, 0, 0]) > 1.0     # the index finger's base joint curled well in
    wrist = hand.skin_grasp(model.samples[0].grasp).joint_positions[0, 0]
    model.turn((0, 1, 0), 30.0)
    turned = hand.skin_grasp(model.samples[0].grasp)
    assert torch.allclose(turned.joint_positions[0, 0], wrist, atol=1e-6)
    model.bend("little", curl_rad=0.1)
    assert model.message.startswith("error: little: not a finger")


def test_the_picked_region_is_a_ball_in_the_assets_own_units_that_holds_the_picks(generated):
    from cgen_tool.generation.region import region_in_scene

    model, _ = generated
    model.clear_region()
    picks = model.object.vertices[[0, 5]]
    for point in picks:
        model.add_region_point(point)
    text = model.region_text()
    assert text.startswith("balls:") and text.count(";") == 1
    region = region_in_scene(text, model.object)
    assert region.contains(picks).all()
    between = picks.mean(0)
    far = model.object.vertices.max(0) + 0.5
    assert not region.contains(far[None]).any()
    # a painted area is its brush strokes, not one ball around them all
    assert region.contains(between[None])[0] == (np.linalg.norm(picks - between, axis=1).min() <= 0.02)
    from cgen_tool.generation.selection import holds_region

    holding = model.holding_region()
    assert holding == [k for k, s in enumerate(model.samples)
                       if holds_region(model.object, s.grasp, model.hand(s.grasp.side), region)]
    model.clear_region()
    assert model.region_text() is None and model.holding_region() == [0, 1, 2]
    model.add_region_point(picks[0])                  # a paint stroke: one undo step
    for point in model.object.vertices[10:14]:
        model.add_region_point(point, stroke=True)
    assert len(model.region) == 5
    model.undo()
    assert model.region == []


def test_re_solving_a_hand_pushed_into_the_object_takes_it_back_out(generated):
    from cgen_tool.measure import metrics

    model, _ = generated
    model.select(0)
    obj = model.object
    centre = 0.5 * (obj.vertices.min(0) + obj.vertices.max(0))

    def volume() -> float:
        grasp = model.samples[0].grasp
        hand = model.hand(grasp.side)
        v = hand.skin_grasp(grasp).vertices[0].numpy().astype(float)
        return metrics.penetration_volume(v, hand.faces.numpy(), obj.vertices, obj.faces)

    wrist = model.hand(model.samples[0].grasp.side).skin_grasp(model.samples[0].grasp).joint_positions[0, 0].numpy()
    inward = (centre - wrist) / np.linalg.norm(centre - wrist)
    model.nudge(0.015 * inward)
    pushed = volume()
    assert model.resolve()
    assert model.wait(300), model.message
    assert model.message == "sample 0 re-solved"
    assert model.samples[0].edited and "sim_displacement_cm" in model.samples[0].grasp.scores
    assert volume() < 0.8 * pushed, (pushed, volume())   # measured: 15.6 -> 9.9 cm3 (see the issue note)


def test_cancel_stops_a_generation_within_two_seconds_and_ends_its_processes(generated, mug_file):
    model, _ = generated
    model.settings.samples, model.settings.preset, model.settings.candidates = 40, "balanced", 3.0
    assert model.generate()
    time.sleep(4.0)
    assert model.busy
    pid = model.worker._process.pid
    start = time.monotonic()
    model.cancel()
    assert time.monotonic() - start < 2.0
    assert not model.busy and model.message == "generate cancelled"
    # the worker and the solver processes it forked stop running (zombies wait for init to reap them)
    while _running_in_group(pid) and time.monotonic() - start < 2.0:
        time.sleep(0.05)
    assert _running_in_group(pid) == []
    model.settings.samples, model.settings.preset, model.settings.candidates = 3, "fast", 1.0


def _running_in_group(group: int) -> list[int]:
    """Processes of the process group ``group`` that have not exited (read from /proc)."""
    from proc_table import processes

    return [p.pid for p in processes() if p.group == group and p.state != "Z"]


def test_failures_become_the_clis_one_line_and_never_an_exception(tmp_path):
    model = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    assert not model.open_object(tmp_path / "missing.obj")
    assert model.message.startswith("error: ") and str(tmp_path / "missing.obj") in model.message
    assert not model.generate() and model.message == "error: open an object first (Asset panel)"
    assert not model.export() and model.message.startswith("error: nothing to export")
    assert not model.open_demo("pybullet/nothing") and "not a bundled object" in model.message
    assert model.open_demo() and model.object.name == "mug"
    model.close()


def test_settings_are_remembered_and_a_broken_settings_file_is_ignored(tmp_path):
    model = AppModel(config=tmp_path, work_dir=tmp_path / "work")
    model.settings.samples, model.settings.side = 12, "either"
    assert model.open_demo("pybullet/duck")
    model.close()
    again = AppModel(config=tmp_path, work_dir=tmp_path / "work2")
    assert again.settings.samples == 12 and again.settings.side == "either"
    assert again.settings.recent[0].endswith("duck.obj")
    (tmp_path / "app.json").write_text(json.dumps({"samples": "many", "side": 3, "seed": 7}))
    assert Settings.load(tmp_path / "app.json") == Settings(seed=7)
    (tmp_path / "app.json").write_text("{not json")
    assert Settings.load(tmp_path / "app.json") == Settings()
    (tmp_path / "app.json").write_text(json.dumps({"side": "both"}))       # saved under the old name of either
    assert Settings.load(tmp_path / "app.json").side == "either"


def test_sample_lists_of_the_export_command():
    assert sample_list(None, 3) == [0, 1, 2]
    assert sample_list("2,0-1,2", 4) == [2, 0, 1]
    for bad, why in (("4", "does not exist"), ("a", "write sample numbers"), ("", "write sample numbers")):
        with pytest.raises(CgenError, match=why):
            sample_list(bad, 3)


def test_export_of_a_results_folder_alone_uses_its_object(generated, tmp_path):
    model, root = generated
    result = registry()["export"](grasps=root / "exported" / "mug", samples="2,0", out=tmp_path, previews=False)
    assert result.folder == tmp_path / "mug"
    written = json.loads((tmp_path / "mug" / "grasps.json").read_text())
    original = json.loads((root / "exported" / "mug" / "grasps.json").read_text())
    assert [g["pose"] for g in written["grasps"]] == [original["grasps"][k]["pose"] for k in (2, 0)]
    assert written["extra"]["provenance"] == original["extra"]["provenance"]


def test_the_viewport_draws_the_object_and_picks_the_surface_under_the_cursor(tmp_path):
    import open3d as o3d

    from cgen_tool.app.desktop import viewport

    model = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    assert model.open_demo()
    v = model.object.vertices
    camera = viewport.OrbitCamera()
    camera.frame(0.5 * (v.min(0) + v.max(0)), float(np.linalg.norm(v.max(0) - v.min(0))) / 2)
    image = viewport.render_view(model, camera, 160, 120)
    grey = np.abs(image.astype(int) - np.array(viewport.OBJECT_GREY) * 255).max(-1) < 60
    assert image.shape == (120, 160, 3) and grey[40:80, 60:100].mean() > 0.5   # the mug fills the middle
    assert (image[0, 0] == viewport.render.to_uint8(np.array(viewport.BACKGROUND))).all()
    pick = viewport.Picker()
    point = pick(model, camera, 80, 60, 160, 120)
    surface = o3d.t.geometry.RaycastingScene()
    surface.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(model.object.faces.astype(np.uint32)))
    assert point is not None
    distance = surface.compute_distance(o3d.core.Tensor(point[None].astype(np.float32))).numpy()[0]
    assert distance < 1e-5                                                      # on the mug's surface
    origin, direction = camera.ray(80, 60, 160, 120)
    assert np.allclose(np.cross(point - origin, direction), 0.0, atol=1e-6)   # on the ray through that pixel
    assert pick(model, camera, 1, 1, 160, 120) is None                          # the corner sees no mug
    model.close()


def test_clean_up_of_a_sequence_takes_the_hands_apart_and_undo_brings_them_back(tmp_path):
    from two_hand_clips import pressed_hands

    from cgen_tool.core.sequence import write_sequence
    from cgen_tool.measure.metrics import hand_hand_penetration
    from cgen_tool.measure.touch import posed_tracks

    write_sequence(tmp_path / "pressed.npz", pressed_hands(7, 10.0, facing="backs"))
    model = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    try:
        assert model.open_sequence(tmp_path / "pressed.npz")
        model.set_frame(3)
        original = model.sequence

        def volume(sequence) -> float:
            posed = posed_tracks(sequence, model.hand)
            return hand_hand_penetration(posed["right"][3], model.hand("right").faces.numpy(),
                                         posed["left"][3], model.hand("left").faces.numpy()).volume_cm3

        assert model.clean_up_sequence()
        assert model.wait(300), model.message
        assert model.sequence is not original and model.sequence_path.parent == tmp_path / "work" / "sequences"
        assert model.message.startswith("clean-up over 7 two-hand frames") and "touching kept in" in model.message
        assert volume(original) > 2.0 and volume(model.sequence) < 0.1 * volume(original)
        model.undo()
        assert model.sequence is original and model.sequence_path == tmp_path / "pressed.npz"
        model.redo()
        assert volume(model.sequence) < 0.1 * volume(original)
    finally:
        model.close()


def test_the_other_hand_is_generated_on_the_sequences_hand_at_the_current_frame(tmp_path):
    from two_hand_clips import pressed_hands

    from cgen_tool.core.sequence import write_sequence

    write_sequence(tmp_path / "pressed.npz", pressed_hands(5, 0.0))
    model = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    try:
        assert model.open_sequence(tmp_path / "pressed.npz")
        model.set_frame(2)
        model.settings.samples, model.settings.preset, model.settings.candidates = 2, "fast", 1.0
        model.settings.side = "left"
        assert model.generate_other_hand()
        assert model.wait(300), model.message
        folder = tmp_path / "work" / "hand_on_hand" / "pressed_frame0002_right_hand"
        assert model.object_path == folder / "object.obj", model.object_path
        assert len(model.samples) == 2 and {s.grasp.side for s in model.samples} == {"left"}, model.message
        assert model.message == "2 left hands on pressed_frame0002_right_hand", model.message
        assert not model.view.sequence and model.selected == 0
    finally:
        model.close()


def test_the_sequence_view_shows_where_the_hands_touch_with_the_heat_map_on(tmp_path):
    from two_hand_clips import pressed_hands

    from cgen_tool.app.desktop.viewport import sequence_meshes
    from cgen_tool.core.sequence import write_sequence
    from cgen_tool.render.sequence_preview import CONTACT_COLORS

    clip = pressed_hands(5, 6.0, facing="backs")
    clip.tracks["right"].present[0] = clip.tracks["left"].present[0] = False
    write_sequence(tmp_path / "pressed.npz", clip)
    model = AppModel(config=tmp_path / "config", work_dir=tmp_path / "work")
    try:
        assert model.open_sequence(tmp_path / "pressed.npz")
        assert sequence_meshes(model) == []                      # frame 0: no hand there
        model.set_frame(2)
        plain = sequence_meshes(model)
        assert len(plain) == 2 and all(m.colors is None for m in plain)
        model.view.heat_map = True
        coloured = sequence_meshes(model)
        for mesh, side in zip(coloured, ("right", "left")):
            assert np.all(np.isclose(mesh.colors, CONTACT_COLORS[side]), axis=1).sum() > 10
    finally:
        model.close()
