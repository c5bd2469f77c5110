"""Grasp synthesis: the object SDF, closing a template onto an object, the filters,
determinism, and the resumable dataset writer with its failure handling."""

from __future__ import annotations

import json
import re
import signal
import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

from cgen_tool.core.cancel import CancelToken, cancel_on_signals
from cgen_tool.synth import runner
from cgen_tool.synth import store as dataset
from cgen_tool.measure import physics
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.objects.sdf import ObjectSDF
from cgen_tool.synth.synthesiser import SynthesisConfig, Synthesiser, load_templates, template_names

# Small and quick: one batch of a few hands, a shorter optimisation.
FAST = SynthesisConfig(batch=6, max_rounds=2, refine_steps=60, push_steps=15, sweep_steps=16,
                       penetration_volume=False)
Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])   # z-up primitive -> y-up


def cylinder(radius=0.02, height=0.14) -> ObjectMesh:
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    return ObjectMesh("cylinder", mesh.vertices @ Y_UP.T, mesh.faces.copy())


def exact_sdf(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32)), nsamples=3).numpy()


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HandModel.builtin("right")


@pytest.fixture(scope="module")
def synthesiser(hand, one_thread) -> Synthesiser:
    return Synthesiser(templates=load_templates(["medium_wrap", "tripod"], hand), config=FAST)   # its own built-in hand


# ------------------------------------------------------------------------------ object SDF

@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_object_sdf_matches_open3d_near_the_surface(shape):
    mesh = trimesh.creation.box((0.08, 0.05, 0.12)) if shape == "box" else trimesh.creation.icosphere(4, 0.04)
    sdf = ObjectSDF(mesh.vertices, mesh.faces)
    assert sdf.watertight and max(sdf.grid.shape[2:]) <= 64
    rng = np.random.default_rng(0)
    surface, _ = trimesh.sample.sample_surface(mesh, 3000, seed=0)
    near = surface + rng.normal(0.0, 0.004, surface.shape)
    error = np.abs(sdf(torch.as_tensor(near, dtype=torch.float32)).numpy() - exact_sdf(mesh, near))
    assert error.mean() < 2e-4 and np.quantile(error, 0.99) < 1.5e-3


def test_object_sdf_far_points_keep_their_sign_and_bound_the_distance():
    mesh = trimesh.creation.box((0.06, 0.06, 0.06))
    sdf = ObjectSDF(mesh.vertices, mesh.faces)
    far = np.random.default_rng(1).uniform(-0.3, 0.3, (2000, 3))
    grid = sdf(torch.as_tensor(far, dtype=torch.float32)).numpy()
    exact = exact_sdf(mesh, far)
    assert np.all(np.sign(grid) == np.sign(exact))
    assert np.all(grid >= exact - 1e-3)           # border value + distance to the box: never an underestimate


def test_object_sdf_is_differentiable_and_points_outwards():
    mesh = trimesh.creation.icosphere(4, 0.04)
    sdf = ObjectSDF(mesh.vertices, mesh.faces)
    p = torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, -0.2]], requires_grad=True)
    sdf(p).sum().backward()
    radial = p.detach() / p.detach().norm(dim=1, keepdim=True)
    cos = (p.grad * radial).sum(1) / p.grad.norm(dim=1)
    assert torch.all(cos > 0.98)


def test_open_mesh_falls_back_to_the_face_normal_sign():
    mesh = trimesh.creation.box((0.06, 0.06, 0.06))
    top = mesh.face_normals[:, 2] > 0.9
    open_mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[~top], process=False)
    sdf = ObjectSDF(open_mesh.vertices, open_mesh.faces)
    assert not sdf.watertight
    inside, outside = np.array([[0.0, 0.0, -0.01], [0.01, -0.01, 0.0]]), np.array([[0.05, 0.0, 0.0], [0.0, 0.0, -0.06]])
    assert np.all(sdf.exact(inside) < 0) and np.all(sdf.exact(outside) > 0)


# --------------------------------------------------------------------------------- templates

def test_every_template_reads_and_suits_some_size(hand):
    names = template_names()
    assert len(names) >= 8
    for template in load_templates(names, hand):
        assert hand.limits.contains(template.closed_angles[None]) and hand.limits.contains(template.open_angles[None])
        assert template.size_range[0] < template.size_range[1]
        assert (13 in template.touch or 14 in template.touch or 15 in template.touch) == template.uses_thumb


# --------------------------------------------------------------------------------- synthesis

def contact_parts(hand: HandModel, vertices: np.ndarray, obj: ObjectMesh, tolerance=0.002) -> set[int]:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(obj.vertices.astype(np.float32)), o3d.core.Tensor(obj.faces.astype(np.uint32)))
    d = scene.compute_signed_distance(o3d.core.Tensor(vertices.astype(np.float32)), nsamples=3).numpy()
    labels = hand.part_labels.numpy()
    return {int(p) for p in np.unique(labels[d <= tolerance])}, float(d.min())


def test_a_wrap_closes_on_a_cylinder_and_passes_the_filters(hand, synthesiser):
    obj = cylinder()
    results = synthesiser.synthesise(obj, 2, seed=3)
    assert results, "no grasp survived the filters"
    for grasp, name, scores in results:
        assert name in ("medium_wrap", "tripod")
        posed = hand.skin(torch.as_tensor(grasp.pose[None], dtype=torch.float32), None,
                          torch.as_tensor(grasp.trans[None], dtype=torch.float32))
        vertices = posed.vertices[0].numpy().astype(np.float64)
        parts, closest = contact_parts(hand, vertices, obj)
        assert closest >= -0.003                              # penetration depth at most 3 mm
        assert len(parts) >= 3 and parts & {13, 14, 15}       # at least 3 parts, the thumb among them
        assert hand.limits.contains(hand.angles(torch.as_tensor(grasp.pose[None], dtype=torch.float32)), tol=1e-3)
        shift = physics.simulation_displacement(vertices, hand.faces.numpy(), obj.vertices, obj.faces,
                                                gravity=(0.0, -9.8, 0.0))
        assert shift <= 2.0 and scores["sim_displacement_cm"] <= 2.0


def test_same_seed_gives_the_same_grasps(synthesiser):
    obj = cylinder(0.018, 0.12)
    first = synthesiser.synthesise(obj, 2, seed=11)
    second = synthesiser.synthesise(obj, 2, seed=11)
    assert first and len(first) == len(second)
    for (a, ta, _), (b, tb, _) in zip(first, second):
        assert ta == tb
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.trans, b.trans)


# ----------------------------------------------------------------------------------- dataset

def write_obj(path, mesh: trimesh.Trimesh) -> None:
    mesh.export(path)


@pytest.fixture()
def small_objects(tmp_path):
    folder = tmp_path / "objects"
    folder.mkdir()
    c = trimesh.creation.cylinder(radius=0.02, height=0.12, sections=32)
    c.vertices = c.vertices @ Y_UP.T
    write_obj(folder / "rod.obj", c)
    write_obj(folder / "ball.obj", trimesh.creation.icosphere(3, 0.03))
    (folder / "corrupt.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\nnot an obj at all\n")
    return folder


def fast_config() -> dict:
    return {"batch": 6, "max_rounds": 1, "refine_steps": 40, "push_steps": 10, "sweep_steps": 12,
            "penetration_volume": False}


def test_dataset_records_a_corrupt_file_and_finishes_the_others(tmp_path, small_objects, monkeypatch, synthesiser):
    monkeypatch.setitem(runner._WORKER, "key", None)
    specs = dataset.resolve_objects([str(small_objects)])
    assert [s["name"] for s in specs] == ["ball", "corrupt", "rod"]
    out = tmp_path / "data"
    manifest = runner.synthesise_dataset(out, specs, per_object=1, workers=1, templates=["medium_wrap", "tripod"],
                                          config=fast_config(), progress=False, seed=3)  # a seed where both get a grasp
    objects = manifest["objects"]
    assert objects["corrupt"]["status"] == "failed" and "corrupt.obj" in objects["corrupt"]["error"]
    assert objects["ball"]["status"] == objects["rod"]["status"] == "done"
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["totals"]["failed"] == 1 and on_disk["totals"]["done"] == 2
    rod = dataset.read_object(out / "rod.npz")
    assert rod["points"].shape == (2048, 3) and rod["normals"].shape == (2048, 3)
    assert rod["params"].shape[1] == 48 + 6 + 3 and len(rod["templates"]) == len(rod["params"])
    assert rod["scores"].shape == (len(rod["params"]), len(rod["score_names"]))

    # read back for evaluation: finished objects only, each rebuilt with its grasps on it
    items = {name: (mesh, grasps) for name, mesh, grasps in dataset.object_grasps(out)}
    assert sorted(items) == ["ball", "rod"]
    mesh, grasps = items["rod"]
    assert len(grasps) == len(rod["params"]) >= 1
    np.testing.assert_allclose(grasps[0].pose, rod["params"][0, :48])
    np.testing.assert_allclose(grasps[0].trans, rod["params"][0, -3:])
    hand = HandModel.builtin()
    posed = hand.skin(torch.as_tensor(grasps[0].pose[None], dtype=hand.dtype),
                      torch.as_tensor(grasps[0].shape[None], dtype=hand.dtype),
                      torch.as_tensor(grasps[0].trans[None], dtype=hand.dtype))
    sdf = exact_sdf(trimesh.Trimesh(mesh.vertices, mesh.faces), posed.vertices[0].numpy())
    assert np.abs(sdf).min() < 0.001 and sdf.min() > -0.003    # on the rod, not through it


def test_dataset_resumes_where_it_stopped(tmp_path, small_objects, monkeypatch):
    specs = [s for s in dataset.resolve_objects([str(small_objects)]) if s["name"] != "corrupt"]
    out = tmp_path / "data"
    kwargs = dict(per_object=1, workers=1, templates=["medium_wrap", "tripod"], config=fast_config(), progress=False)
    first = runner.synthesise_dataset(out, specs[:1], **kwargs)  # "stopped" after the first object
    assert first["runs"][0]["objects"] == 1 and first["runs"][0]["wall_seconds"] > 0
    ran, on_disk = [], []
    real = runner._run_object

    def counting(out_dir, spec, per_object, seed):
        ran.append(spec["name"])
        on_disk.append(json.loads((out / "manifest.json").read_text())["runs"])
        return real(out_dir, spec, per_object, seed)

    monkeypatch.setattr(runner, "_run_object", counting)
    manifest = runner.synthesise_dataset(out, specs, **kwargs)
    assert ran == [specs[1]["name"]]                             # the finished object was skipped
    assert manifest["totals"]["done"] == 2
    assert len(on_disk[0]) == 2 and on_disk[0][1]["objects"] == 0  # the run is on record before any object ends
    run = manifest["runs"][1]
    assert run["objects"] == 1 and run["grasps"] == manifest["objects"][specs[1]["name"]]["grasps"]
    ran.clear()
    runner.synthesise_dataset(out, specs, **kwargs)
    assert ran == []
    with pytest.raises(CgenError, match="other settings"):
        runner.synthesise_dataset(out, specs, **{**kwargs, "per_object": 3})


def test_kill_stops_the_run_after_the_object_even_if_the_signal_is_swallowed(tmp_path, small_objects, monkeypatch):
    specs = [s for s in dataset.resolve_objects([str(small_objects)]) if s["name"] != "corrupt"]
    out = tmp_path / "data"
    real = runner._run_object

    def swallowing(out_dir, spec, per_object, seed):
        try:
            signal.raise_signal(signal.SIGTERM)   # `kill PID` landing inside a library that catches it
        except BaseException:
            pass
        return real(out_dir, spec, per_object, seed)

    monkeypatch.setattr(runner, "_run_object", swallowing)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt), cancel_on_signals(CancelToken(), signal.SIGTERM) as token:
        runner.synthesise_dataset(out, specs, per_object=1, workers=1, templates=["medium_wrap", "tripod"],
                                  config=fast_config(), progress=False, cancel=token)
    on_disk = json.loads((out / "manifest.json").read_text())
    statuses = {name: record["status"] for name, record in on_disk["objects"].items()}
    assert statuses[specs[0]["name"]] in ("done", "failed") and statuses[specs[1]["name"]] == "pending"
    assert on_disk["runs"][-1]["objects"] == 1 and "finished" in on_disk["runs"][-1]
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_checkpoint_restores_the_run_in_a_fresh_folder(tmp_path, small_objects, monkeypatch):
    from cgen_tool.synth.checkpoint import read_checkpoint, restore_checkpoint, save_checkpoint

    specs = dataset.resolve_objects([str(small_objects)])
    kwargs = dict(per_object=1, workers=1, templates=["medium_wrap", "tripod"], config=fast_config(),
                  progress=False, seed=3)
    first, shards = tmp_path / "first", tmp_path / "checkpoint"
    done = runner.synthesise_dataset(first, specs, checkpoint=shards, checkpoint_every=2, **kwargs)
    assert sorted(p.name for p in shards.iterdir()) == ["part-0000.npz", "part-0001.npz"]  # 2 objects, then 1
    assert save_checkpoint(first, shards) is None                                         # nothing new to save
    header, saved = read_checkpoint(shards)
    assert sorted(o["name"] for o in saved) == ["ball", "corrupt", "rod"]
    assert header["runs"][0]["objects"] == 3

    # a fresh checkout: the folder is gone, the run resumes from the checkpoint and runs nothing
    ran = []
    monkeypatch.setattr(runner, "_run_object", lambda *args: ran.append(args[1]["name"]))
    second = tmp_path / "second"
    manifest = runner.synthesise_dataset(second, specs, checkpoint=shards, **kwargs)
    assert ran == []
    assert manifest["totals"] == {**done["totals"], "seconds": manifest["totals"]["seconds"]}
    assert manifest["objects"]["corrupt"]["status"] == "failed"
    for name in ("ball", "rod"):
        a, b = dataset.read_object(first / f"{name}.npz"), dataset.read_object(second / f"{name}.npz")
        for key in ("points", "normals", "params", "scores"):
            np.testing.assert_array_equal(a[key], b[key])
        assert a["templates"] == b["templates"] and int(a["seed"]) == int(b["seed"])
    assert len(manifest["runs"]) == 2                                  # the restored run and this one
    pooled = tmp_path / "pooled"                                       # rebuilt by two worker processes
    assert restore_checkpoint(shards, pooled, workers=2, progress=False) == 3
    assert dataset.read_manifest(pooled)["objects"] == dataset.read_manifest(second)["objects"]
    np.testing.assert_array_equal(dataset.read_object(pooled / "rod.npz")["points"],
                                  dataset.read_object(first / "rod.npz")["points"])

    with pytest.raises(CgenError, match="checkpoint.*other settings.*per_object"):
        runner.synthesise_dataset(tmp_path / "third", specs, checkpoint=shards, **{**kwargs, "per_object": 2})
    (shards / "part-0002.npz").write_bytes(b"not a zip")
    with pytest.raises(CgenError, match="part-0002.npz: not a readable synthesis checkpoint"):
        read_checkpoint(shards)


def test_a_checkpoint_keeps_an_object_that_failed_and_later_succeeded(tmp_path, small_objects):
    from cgen_tool.synth.checkpoint import read_checkpoint, restore_checkpoint, save_checkpoint

    specs = [s for s in dataset.resolve_objects([str(small_objects)]) if s["name"] == "rod"]
    kwargs = dict(per_object=1, workers=1, templates=["medium_wrap", "tripod"], config=fast_config(),
                  progress=False, seed=3)
    out, shards = tmp_path / "data", tmp_path / "checkpoint"
    done = runner.synthesise_dataset(out, specs, **kwargs)
    record = done["objects"]["rod"]
    failed = {**done, "objects": {"rod": {"name": "rod", "spec": record["spec"], "status": "failed", "error": "x"}}}
    dataset.write_manifest(out, failed)
    save_checkpoint(out, shards)                                # saved while it had failed
    dataset.write_manifest(out, done)
    assert save_checkpoint(out, shards) is not None             # done since: saved again
    assert save_checkpoint(out, shards) is None
    _, saved = read_checkpoint(shards)
    assert [o["record"]["status"] for o in saved] == ["done"]   # the later shard wins
    fresh = tmp_path / "fresh"
    assert restore_checkpoint(shards, fresh, progress=False) == 1
    assert dataset.read_manifest(fresh)["objects"]["rod"]["status"] == "done"
    assert len(dataset.read_object(fresh / "rod.npz")["params"]) == record["grasps"]


def test_objects_resolve_from_splits_counts_entries_and_files(tmp_path):
    """The --objects items `make dataset` relies on (train:2199, val), in order, without duplicates."""
    rod = tmp_path / "rod.obj"
    trimesh.creation.cylinder(radius=0.01, height=0.1).export(rod)
    specs = dataset.resolve_objects(["val:3", "pybullet/mug", str(rod), "box/100000"])
    names = [s["name"] for s in specs]
    assert names[:3] == ["pybullet/mug", "box/100000", "cylinder/100000"]   # one per family, in turn
    assert names[3:] == ["rod"] and specs[3] == {"name": "rod", "kind": "file", "path": str(rod.resolve())}
    train = dataset.resolve_objects(["train:2199"])
    assert len(train) == 2199 and len({s["name"] for s in train}) == 2199
    assert not {s["name"] for s in train} & {s["name"] for s in dataset.resolve_objects(["val"])}
    two = dataset.resolve_objects(["two:28"])                     # two-hand objects, two of each family
    assert len(two) == 28 and all(s["name"].startswith("two/") for s in two)
    for item, needle in (("train:x", "the count after ':' must be a whole number"),
                         ("nonsense", "not a split (train, val, two, two_val), posed hands (hands:N), a library "
                                      "entry or a mesh file")):
        with pytest.raises(CgenError, match=re.escape(f"--objects {item}: {needle}")):
            dataset.resolve_objects([item])


def test_grasp_arrays_read_back_what_was_written_and_nothing_when_absent(tmp_path):
    from cgen_tool.core.types import Grasp

    rng = np.random.default_rng(3)
    grasps = [Grasp(side, rng.normal(size=48), rng.normal(size=10), rng.normal(size=3), sample=sample)
              for side, sample in (("right", None), ("left", None), ("right", 0), ("left", 0))]   # then a pair
    path = tmp_path / "mug.npz"
    assert dataset.read_grasp_arrays(path) is None
    dataset.write_grasp_arrays(path, grasps, seconds=2.5)
    back, extra = dataset.read_grasp_arrays(path)
    assert [(g.side, g.sample) for g in back] == [("right", None), ("left", None), ("right", 0), ("left", 0)]
    for a, b in zip(grasps, back):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.shape, b.shape)
        np.testing.assert_array_equal(a.trans, b.trans)
    assert float(extra["seconds"]) == 2.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mug.npz"]   # no temporary file left behind


def test_posed_hands_are_objects_the_engine_can_grasp():
    """``--objects hands:N``: posed left hands, rebuilt the same from their spec, closed and
    hand-sized, different from one another, and the two splits never share a hand."""
    from cgen_tool.synth.store import build_mesh, resolve_objects

    specs = resolve_objects(["hands:3", "hands_val:2"])
    assert [s["name"] for s in specs] == ["hands/0", "hands/1", "hands/2", "hands_val/0", "hands_val/1"]
    assert len({s["seed"] for s in specs}) == 5
    meshes = [build_mesh(s) for s in specs]
    again = build_mesh(specs[1])
    np.testing.assert_array_equal(again.vertices, meshes[1].vertices)
    for mesh in meshes:
        extent = mesh.vertices.max(0) - mesh.vertices.min(0)
        assert 0.08 < extent.max() < 0.25 and np.abs(mesh.vertices.max(0) + mesh.vertices.min(0)).max() < 1e-9
        assert trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight
    assert np.abs(meshes[0].vertices - meshes[2].vertices).max() > 0.005
    with pytest.raises(CgenError, match="say how many posed hands"):
        resolve_objects(["hands"])
