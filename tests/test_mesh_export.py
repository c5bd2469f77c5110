"""Mesh exporters and the atomic-write helpers every writer relies on."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
import trimesh

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from exporters.mesh import SUPPORTED_SUFFIXES, write_mesh, write_scene_glb


@pytest.fixture
def mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hand-sized sphere with jittered, unrounded positions and random colours."""
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    vertices = sphere.vertices + rng.uniform(-1e-3, 1e-3, sphere.vertices.shape) + [0.1, -0.02, 0.03]
    colors = rng.uniform(0, 1, (len(vertices), 3))
    return vertices, sphere.faces, colors


def load_one(path) -> trimesh.Trimesh:
    return trimesh.load(path, process=False, force="mesh")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_write_mesh_round_trips_positions_and_colours(tmp_path, mesh, suffix):
    vertices, faces, colors = mesh
    path = tmp_path / f"hand{suffix}"
    write_mesh(path, vertices, faces, colors)
    back = load_one(path)
    assert len(back.vertices) == len(vertices)
    assert np.abs(back.vertices - vertices).max() < 1e-6
    assert np.array_equal(back.faces, faces)
    assert back.visual.kind == "vertex"
    rgb = back.visual.vertex_colors[:, :3].astype(int)
    assert np.abs(rgb - np.round(colors * 255)).max() <= 1
    if suffix == ".obj":     # normals are in the file, one per vertex, so viewers shade smooth
        written = [line.split()[1:] for line in path.read_text().splitlines() if line.startswith("vn ")]
        smooth = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
        assert np.abs(np.array(written, float) - smooth).max() < 1e-7
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]   # no temp file left behind


def test_write_mesh_without_colours_and_with_uint8_colours(tmp_path, mesh):
    vertices, faces, colors = mesh
    write_mesh(tmp_path / "plain.ply", vertices, faces)
    assert len(load_one(tmp_path / "plain.ply").vertices) == len(vertices)
    rgba = np.concatenate([np.round(colors * 255), np.full((len(colors), 1), 255)], 1).astype(np.uint8)
    write_mesh(tmp_path / "rgba.glb", vertices, faces, rgba)
    assert np.array_equal(load_one(tmp_path / "rgba.glb").visual.vertex_colors, rgba)


def test_write_mesh_suffix_is_case_insensitive(tmp_path, mesh):
    vertices, faces, _ = mesh
    write_mesh(tmp_path / "HAND.OBJ", vertices, faces)
    assert len(trimesh.load(tmp_path / "HAND.OBJ", file_type="obj", process=False).vertices) == len(vertices)


@pytest.mark.parametrize("name", ["hand.stl", "hand"])
def test_unknown_suffix_names_file_and_formats(tmp_path, mesh, name):
    vertices, faces, _ = mesh
    with pytest.raises(CgenError) as err:
        write_mesh(tmp_path / name, vertices, faces)
    assert name in str(err.value)
    assert all(s in str(err.value) for s in SUPPORTED_SUFFIXES)
    assert not list(tmp_path.iterdir())


def test_bad_faces_are_refused(tmp_path, mesh):
    vertices, faces, _ = mesh
    with pytest.raises(ValueError):
        write_mesh(tmp_path / "bad.ply", vertices, faces + len(vertices))


def test_scene_glb_keeps_named_meshes_registered(tmp_path, mesh):
    vertices, faces, colors = mesh
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    path = tmp_path / "scene.glb"
    write_scene_glb(path, {"object": (box.vertices, box.faces, None), "right_hand": (vertices, faces, colors)})
    scene = trimesh.load(path, process=False)
    assert set(scene.geometry) == {"object", "right_hand"}
    assert np.abs(scene.geometry["right_hand"].vertices - vertices).max() < 1e-6
    assert np.abs(scene.geometry["object"].vertices - box.vertices).max() < 1e-6
    for node in ("object", "right_hand"):
        transform, geometry = scene.graph[node]
        assert geometry == node and np.allclose(transform, np.eye(4))    # same frame, no offsets


def test_atomic_write_leaves_nothing_when_the_body_raises(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as handle:
            handle.write(b"partial")
            raise RuntimeError("interrupted")
    assert not list(tmp_path.iterdir())


def test_atomic_write_keeps_the_old_file_until_the_new_one_is_complete(tmp_path):
    target = tmp_path / "manifest.json"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(target, "w") as handle:
            handle.write("new")
            raise KeyboardInterrupt
    assert target.read_text() == "old"
    with atomic_write(target, "w") as handle:
        handle.write("néw")
    assert target.read_text(encoding="utf-8") == "néw"
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]


def test_atomic_write_creates_missing_folders_with_normal_permissions(tmp_path):
    target = tmp_path / "a" / "b" / "mesh.bin"
    before = os.umask(0o022)
    try:
        with atomic_write(target) as handle:
            handle.write(b"x")
    finally:
        os.umask(before)
    assert target.read_bytes() == b"x"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644   # as a plain open() gives, unlike mkstemp's 0o600


def test_ensure_writable_dir_creates_and_returns_the_folder(tmp_path):
    folder = ensure_writable_dir(tmp_path / "x" / "y")
    assert folder.is_dir() and folder == tmp_path / "x" / "y"


def test_ensure_writable_dir_fails_clearly_when_the_folder_cannot_exist(tmp_path):
    # chmod does not stop root (tests may run as root); a regular file in the path does.
    blocker = tmp_path / "some_file"
    blocker.write_text("")
    with pytest.raises(CgenError, match="output folder is not writable") as err:
        ensure_writable_dir(blocker / "sub")
    assert str(blocker / "sub") in str(err.value)
    with pytest.raises(CgenError, match="output folder is not writable"):
        write_mesh(blocker / "sub" / "hand.glb", np.zeros((3, 3)), np.array([[0, 1, 2]]))


def test_obj_keeps_a_uv_map_per_face_corner(tmp_path, mesh):
    """Seams need no split vertices: the vertex order (which tools index) stays the tool's."""
    vertices, faces, _ = mesh
    rng = np.random.default_rng(1)
    coordinates = rng.uniform(0, 1, (2 * len(vertices), 2))
    corners = rng.integers(0, len(coordinates), faces.shape)
    path = tmp_path / "hand.obj"
    write_mesh(path, vertices, faces, uv=(coordinates, corners))
    lines = path.read_text().splitlines()
    vt = np.array([[float(x) for x in l.split()[1:]] for l in lines if l.startswith("vt ")])
    assert np.abs(vt - coordinates).max() < 1e-6
    face_lines = [l.split()[1:] for l in lines if l.startswith("f ")]
    read = np.array([[[int(i) - 1 for i in corner.split("/")] for corner in f] for f in face_lines])
    assert np.array_equal(read[..., 0], faces) and np.array_equal(read[..., 1], corners)
    back = load_one(path)
    assert len(back.vertices) >= len(vertices) and back.visual.uv is not None   # trimesh reads the UVs
    with pytest.raises(ValueError, match="uv corners"):
        write_mesh(tmp_path / "bad.obj", vertices, faces, uv=(coordinates, corners[:-1]))
