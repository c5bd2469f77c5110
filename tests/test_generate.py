"""`cgen-tool generate` end to end with a small model trained here (quality is not the point:
the pipeline from an object file to a validated USD stage and in-limit hands is)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from cli_run import assert_one_line_error, run_cli
from pxr import Usd, UsdSkel

from cgen_tool.learn.cvae import CVAEConfig
from cgen_tool.generation.pipeline import load_generator, object_points, sample_maps
from cgen_tool.core.types import ObjectMesh
from cgen_tool.core.hand_layout import mirror_pose
from cgen_tool.hand.model import HandModel
from cgen_tool.learn.training import export_model, synthetic_cache, train
from exporters.params import read_params


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("model")
    result = train(synthetic_cache(32, 256), root / "run", CVAEConfig.tiny(), epochs=1, batch_size=8,
                   progress=False, log=lambda *_: None)
    return export_model(result["last"], root / "tiny.pt")


def test_the_shipped_model_loads_and_samples_valid_maps():
    """What `generate`, `batch` and `demo` use when no --model is given."""
    model = load_generator()
    assert model.metadata["epoch"] >= 1
    can = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48)
    points, normals, centre = object_points(ObjectMesh("can", can.vertices, can.faces), seed=0)
    maps = sample_maps(model, (points - centre).astype(np.float32), normals.astype(np.float32), n=3, seed=0)
    assert len(maps) == 3
    for m in maps:
        assert m.contact.shape == (2048,) and 0.0 <= m.contact.min() and m.contact.max() <= 1.0
        assert m.part.min() >= 0 and m.part.max() <= 15
        np.testing.assert_allclose(np.linalg.norm(m.direction, axis=1), 1.0, atol=1e-4)
    assert np.abs(maps[0].contact - maps[1].contact).max() > 1e-3      # samples differ


def test_generate_writes_a_stage_of_in_limit_hands(monkeypatch, capsys, tmp_path, tiny_model):
    obj = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48).export(obj)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "3",
                           "--side", "either", "--preset", "fast", "--out", str(tmp_path / "out"))
    assert code == 0, err
    folder = tmp_path / "out" / "can"
    grasps = read_params(folder / "grasps.json")
    assert [g.side for g in grasps] == ["right", "left", "right"]   # either: the hands alternate
    for g in grasps:
        hand = HandModel.builtin("right")
        pose = torch.as_tensor(g.pose if g.side == "right" else mirror_pose(g.pose),
                               dtype=torch.float32)[None]
        assert hand.limits.contains(hand.angles(pose), tol=1e-3).all()
    stage = Usd.Stage.Open(str(folder / "stage.usda"))
    skeletons = {p.GetPath().pathString for p in stage.TraverseAll() if p.IsA(UsdSkel.Skeleton)}
    assert skeletons == {"/Root/RightHand/RightSkeleton"}          # sample 0 is a right hand; the left one is off
    stage.GetPrimAtPath("/Root").GetVariantSet("sample").SetVariantSelection("sample_001")
    assert stage.GetPrimAtPath("/Root/LeftHand/LeftSkeleton").IsActive() and not stage.GetPrimAtPath("/Root/RightHand").IsActive()
    assert (folder / "preview.png").exists() and (folder / "contact.png").exists()


def test_generate_writes_the_formats_asked_for(monkeypatch, capsys, tmp_path, tiny_model):
    obj = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48).export(obj)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "2",
                           "--preset", "fast", "--candidates", "1", "--lock", "contact", "--no-previews",
                           "--stage-format", "usdc", "--mesh-format", "glb", "--out", str(tmp_path / "out"))
    assert code == 0, err
    folder = tmp_path / "out" / "can"
    assert (folder / "stage.usdc").read_bytes()[:8] == b"PXR-USDC" and not (folder / "stage.usda").exists()
    for k in range(2):
        hand = trimesh.load(folder / f"hand_{k:03d}.glb", force="mesh", process=False)
        assert len(hand.vertices) == 1610
    assert not list(folder.glob("hand_*.obj")) and not (folder / "preview.png").exists()
    assert len(read_params(folder / "grasps.json")) == 2


def test_generate_bad_inputs(monkeypatch, capsys, tmp_path, tiny_model):
    missing = tmp_path / "nope.obj"
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(missing), "--model", str(tiny_model),
                           "--out", str(tmp_path / "o"))
    assert_clean_failure(code, err, tmp_path / "o", "nope.obj", "file not found")
    obj = tmp_path / "box.obj"
    trimesh.creation.box([60.0, 40.0, 30.0]).export(obj)  # millimetres
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tmp_path / "none.pt"),
                           "--out", str(tmp_path / "o"))
    assert code == 1 and "none.pt" in err
    assert not (tmp_path / "o").exists()


def assert_clean_failure(code: int, err: str, out_dir, *needles: str) -> None:
    """The contract for bad input: one ``error:`` line naming the problem, and no output folder."""
    assert_one_line_error(code, err, *needles)
    assert not out_dir.exists()


def write_huge_ply(path, n_faces: int) -> None:
    """A binary PLY of ``n_faces`` triangles over one tetrahedron's vertices: over a
    million faces in ~13 MB, written in well under a second."""
    vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], "<f4")
    faces = np.zeros(n_faces, np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    faces["n"] = 3
    faces["v"] = np.tile([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], (n_faces // 4 + 1, 1))[:n_faces]
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_bytes(header.encode() + vertices.tobytes() + faces.tobytes())


BAD_OBJECTS = {
    "corrupt.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nend_header\n\x01\xff",
                    "cannot read"),
    "empty.obj": (b"", "no triangle geometry"),
    "nan.obj": (b"v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n", "NaN"),
    "huge.ply": (None, "too many faces (1,000,002 > limit 1,000,000)"),
}


@pytest.mark.parametrize("name", list(BAD_OBJECTS))
def test_generate_refuses_bad_objects_in_one_line(monkeypatch, capsys, tmp_path, tiny_model, name):
    content, needle = BAD_OBJECTS[name]
    path = tmp_path / name
    if content is None:
        write_huge_ply(path, 1_000_002)
    else:
        path.write_bytes(content)
    out_dir = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(path), "--model", str(tiny_model), "-n", "1",
                           "--preset", "fast", "--out", str(out_dir))
    assert_clean_failure(code, err, out_dir, name, needle)


def test_generate_refuses_an_unwritable_out_before_any_work(monkeypatch, capsys, tmp_path, tiny_model):
    obj = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=24).export(obj)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")

    def no_generation(*args, **kwargs):
        raise AssertionError("grasps were generated for an output folder that cannot exist")

    monkeypatch.setattr("cgen_tool.generation.pipeline.generate_grasps", no_generation)
    for out_dir in (blocker, blocker / "sub"):
        code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "1",
                               "--preset", "fast", "--out", str(out_dir))
        assert_one_line_error(code, err, "a_file")
        assert "not writable" in err or "not a folder" in err
        assert blocker.read_text() == "not a folder"


def test_generate_on_an_open_mesh_in_millimetres(monkeypatch, capsys, tmp_path, tiny_model):
    """An open bowl modelled in mm, no --units: a warning line, units detected and reported,
    and a grasp at metre scale (one generation run covers both, to keep the test short)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    bowl = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] < 30.0])
    path = tmp_path / "bowl_mm.stl"
    bowl.export(path)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(path), "--model", str(tiny_model), "-n", "1",
                           "--preset", "fast", "--no-previews", "--out", str(tmp_path / "out"))
    assert code == 0, err
    note = [line for line in err.splitlines() if line.startswith(str(path))]
    assert len(note) == 1 and "assumed mm" in note[0] and "warning: open or non-manifold" in note[0], err
    folder = tmp_path / "out" / "bowl_mm"
    assert len(read_params(folder / "grasps.json")) == 1
    obj = trimesh.load(folder / "object.obj", force="mesh", process=False)
    assert obj.extents.max() == pytest.approx(0.1, abs=2e-3)
    hand = trimesh.load(folder / "hand_000.obj", force="mesh", process=False)
    assert 0.08 < hand.extents.max() < 0.3                                  # a hand, in metres
    assert np.linalg.norm(hand.vertices.mean(0) - obj.bounds.mean(0)) < 0.2  # beside the bowl, not 1000x off


def test_console_script_prints_only_the_error_line(tmp_path):
    """Through the installed entry point, so that output below Python's sys.stderr (a C
    library's banner at import) would show: stderr must hold the error line alone."""
    bad = tmp_path / "corrupt.ply"
    bad.write_bytes(BAD_OBJECTS["corrupt.ply"][0])
    exe = Path(sys.executable).with_name("cgen-tool")
    result = subprocess.run([str(exe), "generate", str(bad), "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: cannot read PLY file"), result.stderr
    assert not (tmp_path / "out").exists()


def test_the_model_report_reuses_grasps_only_from_the_same_model_and_request(tmp_path, monkeypatch, tiny_model):
    from cgen_tool.generation.pipeline import GenerateRequest

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    from model_report import generation_key

    request = GenerateRequest(samples=20, seed=0)
    key = generation_key(tiny_model, request)
    assert len(key) == 16 and generation_key(tiny_model, GenerateRequest(samples=20, seed=0)) == key
    assert generation_key(tiny_model, GenerateRequest(samples=20, seed=1)) != key
    assert generation_key(tiny_model, GenerateRequest(samples=20, seed=0, candidates=1.5)) != key
    other = tmp_path / "other.pt"
    other.write_bytes(Path(tiny_model).read_bytes() + b"\0")
    assert generation_key(other, request) != key


def test_the_model_reports_group_table_weighs_each_object_by_its_grasps(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    from model_report import group_table, object_groups

    ours = {"box/1": {"held_all_six": 0.5, "held_down": 1.0, "thumb_opposition": 1.0, "penetration_volume": 0.3},
            "box/2": {"held_all_six": 0.0, "held_down": 0.5, "thumb_opposition": 0.5, "penetration_volume": 0.1},
            "mug/1": {"held_all_six": 1.0, "held_down": 1.0, "thumb_opposition": 0.25, "penetration_volume": 0.2}}
    theirs = {"box/1": {"held_all_six": 1.0, "held_down": 1.0}, "mug/1": {"held_all_six": 0.25, "held_down": 1.0}}
    # box/2: the synthesiser found no grasp, so it has no synthesised figures and weighs nothing there
    counts = {"box/1": (20, 3), "box/2": (10, 0), "mug/1": (20, 4)}
    groups = object_groups(counts, per_object=6)       # grasped: at least 3 of 6 found
    assert list(groups.values()) == [["box/1", "box/2"], ["mug/1"], ["box/1", "mug/1"], ["box/2"],
                                     ["box/1", "box/2", "mug/1"]]
    rows = group_table(ours, theirs, counts, groups)
    assert rows[2].split(" | ")[:5] == ["| box", "2", "3", "0.33 / 1.00", "0.83 / 1.00"]  # (20 * 0.5 + 10 * 0) / 30
    assert rows[2].split(" | ")[5:] == ["0.83", "0.23 |"]
    assert rows[3] == "| mug | 1 | 4 | 1.00 / 0.25 | 1.00 / 1.00 | 0.25 | 0.20 |"
    assert rows[4].startswith("| **synthesiser found ≥ 3 of 6** | 2 | 7 | 0.75 / 0.57 |")  # (3 * 1 + 4 * 0.25) / 7
    assert rows[5].startswith("| **synthesiser found < 3** | 1 | 0 | 0.00 / - |")
    assert rows[6].startswith("| **all** | 3 | 7 | 0.60 / 0.57 |")                         # (10 + 0 + 20) / 50


def test_solving_in_two_forked_processes_gives_the_grasps_of_one(monkeypatch):
    from cgen_tool.generation import pipeline as generation
    from cgen_tool.contact.solver import ContactSolver

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    obj = ObjectMesh("sphere", np.asarray(sphere.vertices), np.asarray(sphere.faces))
    points, normals, _ = object_points(obj, 0)
    maps = sample_maps(load_generator(), points.astype(np.float32), normals.astype(np.float32), 5, 0)
    solver = ContactSolver(HandModel.builtin("right"))
    here = generation.solve_split(solver, maps, "left", "fast", 0, processes=2)   # too few maps to split
    assert all(g.maps.contact is m.contact for g, m in zip(here, maps))
    monkeypatch.setattr(generation, "MAPS_A_WORKER", 2)
    forked = generation.solve_split(solver, maps, "left", "fast", 0, processes=2)
    assert [g.side for g in forked] == ["left"] * 5
    for a, b, m in zip(here, forked, maps):          # the same hands, in the same order
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-4)
        np.testing.assert_allclose(b.trans, a.trans, atol=1e-5)
        assert b.maps.contact is not m.contact     # came back from a worker, pickled
        np.testing.assert_array_equal(b.maps.contact, m.contact)
    assert np.abs(here[0].pose - here[1].pose).max() > 0.05        # and the hands differ from each other


def test_artist_outputs_record_how_they_were_made_and_no_path_of_this_machine(monkeypatch, capsys, tmp_path,
                                                                              tiny_model):
    """Per-sample stages, animated GLBs, the lift, a naming preset and the hold test through the CLI; the
    centimetre preset's Blender warning; provenance in grasps.json and the stage; and not one
    byte of any output naming a folder of this machine."""
    assets = tmp_path / "my assets"
    assets.mkdir()
    obj = assets / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48).export(obj)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "2",
                           "--side", "both", "--preset", "fast", "--candidates", "1", "--no-previews", "--seed", "5",
                           "--export-preset", "maya", "--joint-names", "mixamo", "--lift-frames", "6",
                           "--sample-stages", "--gltf", "--hold-test", "--out", str(out))
    assert code == 0, err
    assert "import it into Blender with Scale 0.01" in err
    assert "--side both is now called --side either" in err      # the old name still works, and says so
    folder = out / "can"
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert {"stage.usda", "can.usda", "shot.usda", "samples/sample_000.usda", "samples/sample_001.usda",
            "sample_000.glb", "sample_001.glb", "grasps.json"} <= names
    document = __import__("json").loads((folder / "grasps.json").read_text())
    extra = document["extra"]
    for record in document["grasps"]:      # each kept grasp says what kind of grasp it is
        scores = record["scores"]
        assert {"thumb_opposition", "fingers_in_contact", "palm_contact", "open_palm"} <= set(scores)
        assert scores["open_palm"] in (0.0, 1.0) and 0 <= scores["fingers_in_contact"] <= 4
        assert scores["hold_directions"] in range(7) and scores["held_down"] in (0.0, 1.0)   # --hold-test
    provenance = extra["provenance"]
    assert provenance["model"]["file"] == tiny_model.name and len(provenance["model"]["sha256"]) == 64
    assert provenance["seed"] == 5 and provenance["settings"]["side"] == "either" and extra["source"] == "can.ply"
    assert provenance["settings"]["hold_test"] is True
    stage = Usd.Stage.Open(str(folder / "stage.usda"))
    recorded = stage.GetRootLayer().customLayerData["cgen"]
    assert recorded["model"]["sha256"] == provenance["model"]["sha256"] and recorded["export"]["jointNames"] == "mixamo"
    assert stage.GetEndTimeCode() == 1 + 24 + 6 + 12
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Root/RightHand/RightSkeleton"))
    assert skeleton.GetJointNamesAttr().Get()[1] == "RightHandIndex1"
    machine = [str(p).encode() for p in (tmp_path, Path.cwd(), Path.home(), tiny_model.parent)]
    for path in folder.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            assert not [m for m in machine if m in data], path


def test_up_z_on_a_z_up_mug_gives_the_grasps_of_the_y_up_mug(monkeypatch, capsys, tmp_path, tiny_model):
    """The same mug, written Y-up and Z-up: with --up z the second stands up as the first, so
    the same seed gives the same grasps, and the axis is recorded in grasps.json and the stage."""
    import json

    from cgen_tool.objects.library import build_object, library
    from cgen_tool.objects.loading import UP_AXES

    mug = build_object(next(s for s in library("val") if s.name == "pybullet/mug"))
    written = {}
    for up in ("y", "z"):
        path = tmp_path / up / "mug.obj"
        path.parent.mkdir()
        trimesh.Trimesh(mug.vertices @ UP_AXES[up], mug.faces, process=False).export(path)
        code, _, err = run_cli(monkeypatch, capsys, "generate", str(path), "--model", str(tiny_model), "-n", "2",
                               "--preset", "fast", "--candidates", "1", "--no-previews", "--units", "m",
                               "--up", up, "--out", str(tmp_path / up / "out"))
        assert code == 0, err
        written[up] = tmp_path / up / "out" / "mug"
    ours, theirs = (read_params(written[up] / "grasps.json") for up in ("z", "y"))
    for a, b in zip(ours, theirs):
        assert np.abs(a.pose - b.pose).max() < 1e-3 and np.abs(a.trans - b.trans).max() < 1e-4
    assert json.loads((written["z"] / "grasps.json").read_text())["extra"]["up"] == "z"
    stage = Usd.Stage.Open(str(written["z"] / "stage.usda"))
    assert stage.GetRootLayer().customLayerData["cgen"]["objectUpAxis"] == "z"


def test_region_parsing_and_its_frame():
    """ball:/balls:/box: in the asset's units and axes, turned into the scene frame as the object was."""
    from cgen_tool.core.errors import CgenError
    from cgen_tool.generation.region import parse_region, region_in_scene

    for bad, needle in (("sphere:0,0,0,1", "write ball:"), ("ball:0,0,1", "takes 4"), ("ball:0,0,0,-1", "radius"),
                        ("box:0,0,0,1,1,nan", "finite"), ("box:1,0,0,0,1,1", "below"), ("box:a,b", "numbers")):
        with pytest.raises(CgenError, match=needle):
            parse_region(bad)
    zup_cm = ObjectMesh("mug", np.zeros((4, 3)), np.zeros((1, 3), int), scale_to_metres=0.01, up_axis="z")
    ball = region_in_scene("ball:0,-4,10,2", zup_cm)                 # file (x, y, z) cm -> scene (x, z, -y) m
    assert np.allclose(ball.centre, [0.0, 0.1, 0.04]) and ball.radius == pytest.approx(0.02)
    assert ball.contains(np.array([[0.0, 0.1, 0.05], [0.0, 0.1, 0.07]])).tolist() == [True, False]
    box = region_in_scene("box:0,0,0,1,2,3", zup_cm)
    assert np.allclose(box.low, [0.0, 0.0, -0.02]) and np.allclose(box.high, [0.01, 0.03, 0.0])
    # a painted area: the union of its balls, each turned and scaled as one ball is
    painted = region_in_scene("balls:0,-4,10,2;0,-4,20,1", zup_cm)
    assert np.allclose(painted.balls, [[0.0, 0.1, 0.04, 0.02], [0.0, 0.2, 0.04, 0.01]])
    assert painted.contains(np.array([[0.0, 0.1, 0.05], [0.0, 0.205, 0.04], [0.0, 0.15, 0.04]])).tolist() == \
        [True, True, False]
    assert np.allclose(painted.low, [-0.02, 0.08, 0.02]) and np.allclose(painted.high, [0.02, 0.21, 0.06])
    for bad, needle in (("balls:0,0,0,1;0,0,1", "takes 4"), ("balls:0,0,0,1;0,0,0,0", "radius"),
                        ("balls:" + ";".join(["0,0,0,1"] * 1001), "at most 1000")):
        with pytest.raises(CgenError, match=needle):
            parse_region(bad)


def test_region_keeps_grasps_held_there_and_refuses_one_off_the_object(monkeypatch, capsys, tmp_path, tiny_model):
    """Every kept grasp has the thumb and two fingers inside the region (the shipped model: the
    tiny one's maps are noise); a region beside the object is a one-line error naming it."""
    from cgen_tool.generation.region import region_in_scene
    from cgen_tool.generation.selection import holds_region
    from cgen_tool.objects.loading import load_object

    obj = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48).export(obj)
    region = "box:-0.05,-0.05,0.0,0.05,0.05,0.07"                  # the can's upper half (its axis is z; read as y)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "-n", "2", "--preset", "fast",
                           "--candidates", "3", "--no-previews", "--units", "m", "--region", region,
                           "--out", str(tmp_path / "out"))
    assert code == 0, err
    grasps = read_params(tmp_path / "out" / "can" / "grasps.json")
    mesh = load_object(obj, units="m").mesh
    hand = HandModel.builtin("right")
    assert grasps and all(holds_region(mesh, g, hand, region_in_scene(region, mesh)) for g in grasps)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--model", str(tiny_model), "-n", "2",
                           "--preset", "fast", "--units", "m", "--region", "ball:1,1,1,0.01",
                           "--out", str(tmp_path / "off"))
    lines = err.strip().splitlines()                                  # the load note, then the error
    assert code == 1 and "Traceback" not in err and lines[-1].startswith(f"error: {obj}: the region (ball of 1 cm")
    assert "holds 0 of the object's 2048 surface samples" in lines[-1]
    assert not (tmp_path / "off" / "can").exists()
