"""Asset loading: every format into metres, unit detection, bad inputs, surface sampling."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from cgen_tool.objects.loading import detect_units, load_object, sample_surface
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ObjectMesh

BOX_SIDES = np.array([0.1, 0.06, 0.04])
BOX_OFFSET = np.array([0.01, 0.02, 0.03])


def _box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=BOX_SIDES)
    box.apply_translation(BOX_OFFSET)
    return box


def _volume(mesh: ObjectMesh) -> float:
    return float(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).volume)


# -- round trips -----------------------------------------------------------------------

@pytest.mark.parametrize("suffix", ["obj", "ply", "stl", "off", "glb"])
def test_mesh_formats_round_trip_in_metres(tmp_path, suffix):
    path = tmp_path / f"box.{suffix}"
    _box().export(path)
    loaded = load_object(path)
    assert (loaded.units, loaded.detected) == ("m", True)
    assert loaded.is_watertight
    assert len(loaded.mesh.faces) == 12
    np.testing.assert_allclose(loaded.mesh.vertices.min(0), BOX_OFFSET - BOX_SIDES / 2, atol=1e-6)
    np.testing.assert_allclose(loaded.mesh.vertices.max(0), BOX_OFFSET + BOX_SIDES / 2, atol=1e-6)
    assert _volume(loaded.mesh) == pytest.approx(np.prod(BOX_SIDES), rel=1e-5)
    assert loaded.mesh.source == str(path) and loaded.mesh.name == "box"


def test_glb_scene_applies_node_transforms(tmp_path):
    scene = trimesh.Scene()
    cube = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    scene.add_geometry(cube, node_name="a", transform=trimesh.transformations.translation_matrix([0.1, 0, 0]))
    scene.add_geometry(cube, node_name="b", transform=trimesh.transformations.translation_matrix([-0.1, 0, 0]))
    path = tmp_path / "two.glb"
    scene.export(path)
    loaded = load_object(path)
    assert len(loaded.mesh.faces) == 24
    np.testing.assert_allclose(loaded.mesh.vertices.min(0), [-0.11, -0.01, -0.01], atol=1e-6)
    np.testing.assert_allclose(loaded.mesh.vertices.max(0), [0.11, 0.01, 0.01], atol=1e-6)


def _write_usd_cube(path, meters_per_unit: float | None, half: float = 50.0, shift: float = 100.0) -> None:
    """A cube of side ``2 * half`` as six quads, under an Xform moved ``shift`` along x."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    if meters_per_unit is not None:
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    xform = UsdGeom.Xform.Define(stage, "/World")
    xform.AddTranslateOp().Set(Gf.Vec3d(shift, 0, 0))
    mesh = UsdGeom.Mesh.Define(stage, "/World/Cube")
    h = half
    mesh.CreatePointsAttr([(-h, -h, -h), (h, -h, -h), (h, h, -h), (-h, h, -h), (-h, -h, h), (h, -h, h), (h, h, h), (-h, h, h)])
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7])
    stage.GetRootLayer().Save()


def test_usd_stage_in_millimetres_loads_in_metres(tmp_path):
    path = tmp_path / "cube.usda"
    _write_usd_cube(path, meters_per_unit=0.001)
    loaded = load_object(path)
    assert (loaded.units, loaded.detected) == ("mm", False)
    assert "metersPerUnit" in loaded.note
    assert loaded.is_watertight and len(loaded.mesh.faces) == 12
    np.testing.assert_allclose(loaded.mesh.vertices.min(0), [0.05, -0.05, -0.05], atol=1e-9)
    np.testing.assert_allclose(loaded.mesh.vertices.max(0), [0.15, 0.05, 0.05], atol=1e-9)
    assert _volume(loaded.mesh) == pytest.approx(1e-3, rel=1e-9)   # positive: faces point outwards


def test_usdz_package_loads(tmp_path):
    from pxr import Sdf, UsdUtils

    layer = tmp_path / "cube.usdc"
    _write_usd_cube(layer, meters_per_unit=0.01, half=4.0, shift=0.0)
    package = tmp_path / "cube.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(layer)), str(package))
    loaded = load_object(package)
    assert loaded.units == "cm"
    np.testing.assert_allclose(np.ptp(loaded.mesh.vertices, axis=0), [0.08, 0.08, 0.08], atol=1e-9)


def test_usd_with_invalid_units_is_refused(tmp_path):
    path = tmp_path / "cube.usda"
    _write_usd_cube(path, meters_per_unit=-1.0)
    with pytest.raises(CgenError, match="cube.usda: invalid metersPerUnit"):
        load_object(path)


def test_usd_without_declared_units_is_detected(tmp_path):
    path = tmp_path / "cube.usda"
    _write_usd_cube(path, meters_per_unit=None, half=60.0, shift=0.0)
    loaded = load_object(path)
    assert (loaded.units, loaded.detected) == ("mm", True)
    assert np.ptp(loaded.mesh.vertices, axis=0).max() == pytest.approx(0.12)


# -- units ---------------------------------------------------------------------------

def test_a_120_unit_mesh_is_detected_as_millimetres_and_units_override(tmp_path):
    box = trimesh.creation.box(extents=[120.0, 80.0, 40.0])
    path = tmp_path / "mm_box.obj"
    box.export(path)
    detected = load_object(path)
    assert (detected.units, detected.detected) == ("mm", True)
    assert "assumed mm" in detected.note
    assert np.ptp(detected.mesh.vertices, axis=0).max() == pytest.approx(0.12)
    assert detected.mesh.scale_to_metres == pytest.approx(0.001)
    given = load_object(path, units="cm")
    assert (given.units, given.detected) == ("cm", False)
    assert np.ptp(given.mesh.vertices, axis=0).max() == pytest.approx(1.2)


@pytest.mark.parametrize("extent, unit, plausible", [
    (0.1, "m", True), (1.0, "m", True), (10.0, "cm", True), (30.0, "cm", True), (60.0, "mm", True),
    (100.0, "mm", True), (120.0, "mm", True), (1000.0, "mm", True), (0.001, "m", False), (5000.0, "mm", False),
])
def test_unit_rule(extent, unit, plausible):
    chosen, note = detect_units(extent)
    assert chosen == unit
    assert ("implausible" not in note) == plausible


def test_unknown_units_are_refused(tmp_path):
    path = tmp_path / "box.obj"
    _box().export(path)
    with pytest.raises(CgenError, match="box.obj.*units"):
        load_object(path, units="furlong")


# -- repairs and warnings ----------------------------------------------------------------

def test_split_vertices_are_merged_so_the_mesh_is_closed(tmp_path):
    box = _box()
    soup = trimesh.Trimesh(box.triangles.reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    path = tmp_path / "soup.ply"
    soup.export(path)
    loaded = load_object(path)
    assert loaded.is_watertight and len(loaded.mesh.vertices) == 8


def test_inside_out_mesh_is_turned_outwards(tmp_path):
    box = _box()
    box.invert()
    path = tmp_path / "inverted.obj"
    box.export(path)
    assert _volume(load_object(path).mesh) > 0


def test_open_mesh_loads_with_a_warning(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    keep = sphere.triangles_center[:, 2] < 0.03          # cut off a cap: a hole too large to fill
    bowl = trimesh.Trimesh(sphere.vertices, sphere.faces[keep])
    path = tmp_path / "bowl.obj"
    bowl.export(path)
    loaded = load_object(path)
    assert not loaded.is_watertight
    assert "warning" in loaded.note and "open" in loaded.note


# -- bad inputs -------------------------------------------------------------------------------

def _write(path, text: str | bytes) -> None:
    path.write_bytes(text if isinstance(text, bytes) else text.encode())


BAD_INPUTS = {
    "missing.obj": (None, "not found"),
    "corrupt.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nend_header\n\x01\x02\xff", "cannot read"),
    "random.ply": (bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8)), "cannot read"),
    "empty.obj": ("", "no triangle geometry"),
    "points.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangle geometry"),
    "nan.obj": ("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n", "NaN"),
    "inf.off": ("OFF\n4 2 0\n0 0 0\ninf 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n", "infinite"),
    "zero_area.obj": ("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 2\nf 3 4 4\n", "zero area"),
    "flat.obj": ("v 0 0 0\nv 0.1 0 0\nv 0.1 0.1 0\nv 0 0.1 0\nf 1 2 3\nf 1 3 4\n", "no volume"),
    "bad_index.ply": (
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n0.1 0 0\n0 0.1 0\n0 0 0.1\n3 0 1 2\n3 0 2 9\n", "out of range",
    ),
    "bad_index.off": ("OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 9\n", "index"),
    "broken.usda": ("#usda 1.0\n( garbage", "cannot read USD"),
    "junk.usdc": (b"garbage\x00\x01", "cannot read USD"),
    "model.fbx": ("not supported", "unsupported object format"),
}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_inputs_give_one_line_errors_naming_the_file(tmp_path, name):
    content, expected = BAD_INPUTS[name]
    path = tmp_path / name
    if content is not None:
        _write(path, content)
    with pytest.raises(CgenError) as raised:
        load_object(path)
    message = str(raised.value)
    assert name in message
    assert expected.lower() in message.lower()
    assert "\n" not in message


def test_too_many_faces_says_how_many_and_the_limit(tmp_path):
    path = tmp_path / "box.stl"
    _box().export(path)
    with pytest.raises(CgenError, match=r"box\.stl: too many faces \(12 > limit 5\)"):
        load_object(path, max_faces=5)


@pytest.mark.parametrize("counts, indices, expected", [
    ([3, 3], [0, 1, 2, 3], "inconsistent faceVertexCounts"),
    ([3, 2], [0, 1, 2, 0, 3], "fewer than 3"),
    ([3, 3], [0, 1, 2, 0, 2, 5], "out of range"),
])
def test_bad_usd_topology_is_refused(tmp_path, counts, indices, expected):
    from pxr import Usd, UsdGeom

    path = tmp_path / "topology.usda"
    stage = Usd.Stage.CreateNew(str(path))
    bad = UsdGeom.Mesh.Define(stage, "/Bad")
    bad.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)])
    bad.CreateFaceVertexCountsAttr(counts)
    bad.CreateFaceVertexIndicesAttr(indices)
    # A valid tetrahedron after it: a bad index in the first mesh must not borrow its vertices.
    good = UsdGeom.Mesh.Define(stage, "/Good")
    good.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)])
    good.CreateFaceVertexCountsAttr([3, 3, 3, 3])
    good.CreateFaceVertexIndicesAttr([0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3])
    stage.GetRootLayer().Save()
    with pytest.raises(CgenError, match=f"topology.usda.*{expected}"):
        load_object(path)


# -- surface sampling ----------------------------------------------------------------------------

def _box_mesh() -> ObjectMesh:
    box = trimesh.creation.box(extents=BOX_SIDES)
    return ObjectMesh("box", np.asarray(box.vertices), np.asarray(box.faces))


def test_sampling_is_deterministic_per_seed():
    mesh = _box_mesh()
    a, b, c = sample_surface(mesh, 512, seed=7), sample_surface(mesh, 512, seed=7), sample_surface(mesh, 512, seed=8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])


def test_samples_lie_on_the_surface_with_unit_outward_normals():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    mesh = ObjectMesh("sphere", np.asarray(sphere.vertices), np.asarray(sphere.faces))
    points, normals = sample_surface(mesh, 2048, seed=0)
    assert points.shape == normals.shape == (2048, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(sphere.vertices.astype(np.float32)), o3d.core.Tensor(sphere.faces.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert distance.max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert (np.einsum("nc,nc->n", normals, points) > 0).all()


def test_sampling_is_area_weighted():
    points, _ = sample_surface(_box_mesh(), 40_000, seed=1)
    on_x_faces = np.isclose(np.abs(points[:, 0]), BOX_SIDES[0] / 2).mean()
    y, z = BOX_SIDES[1], BOX_SIDES[2]
    expected = (y * z) / (BOX_SIDES[0] * y + BOX_SIDES[0] * z + y * z)
    assert on_x_faces == pytest.approx(expected, abs=0.01)


# -- the object's up axis ----------------------------------------------------------------------


def _lying_mug(tmp_path, up: str):
    """The demo mug (Y-up) written as a file whose up axis is ``up``, and the original."""
    from cgen_tool.objects.library import build_object, library
    from cgen_tool.objects.loading import UP_AXES

    mug = build_object(next(s for s in library("val") if s.name == "pybullet/mug"))
    path = tmp_path / f"mug_{up.replace('-', 'minus_')}.obj"
    trimesh.Trimesh(mug.vertices @ UP_AXES[up], mug.faces, process=False).export(path)   # the inverse turn
    return path, mug


@pytest.mark.parametrize("up", ["z", "-z", "-y"])
def test_an_asset_with_another_up_axis_stands_up_as_the_y_up_one(tmp_path, up):
    path, mug = _lying_mug(tmp_path, up)
    lying = load_object(path, units="m")
    standing = load_object(path, units="m", up=up)
    assert standing.up == up and standing.mesh.up_axis == up and "up: " + up + " (given)" in standing.note
    assert np.abs(np.sort(standing.mesh.vertices, 0) - np.sort(mug.vertices, 0)).max() < 1e-7   # the OBJ's digits
    assert np.abs(np.sort(lying.mesh.vertices, 0) - np.sort(mug.vertices, 0)).max() > 0.005   # read as y: not standing


def test_a_z_up_usd_stage_is_stood_up_by_its_up_axis(tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "tall.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    box = trimesh.creation.box([0.04, 0.06, 0.2])                   # tall along z, the stage's up
    mesh = UsdGeom.Mesh.Define(stage, "/Tall")
    mesh.CreatePointsAttr([tuple(v) for v in box.vertices])
    mesh.CreateFaceVertexCountsAttr([3] * len(box.faces))
    mesh.CreateFaceVertexIndicesAttr(box.faces.reshape(-1).tolist())
    stage.GetRootLayer().Save()
    loaded = load_object(path)
    assert loaded.up == "z" and "up: z (the stage's upAxis)" in loaded.note
    np.testing.assert_allclose(np.ptp(loaded.mesh.vertices, 0), [0.04, 0.2, 0.06], atol=1e-9)   # tall along +y
    assert load_object(path, up="y").up == "y"                      # a given axis wins


def test_bad_up_axes_are_one_line_errors(tmp_path):
    path = tmp_path / "cube.usda"
    _write_usd_cube(path, meters_per_unit=1.0)
    with pytest.raises(CgenError, match="unknown up axis 'x'"):
        load_object(path, up="x")
    text = path.read_text().replace("(\n", '(\n    upAxis = "X"\n', 1)
    path.write_text(text)
    with pytest.raises(CgenError, match=r"invalid upAxis 'x' in the stage metadata") as info:
        load_object(path)
    assert "\n" not in str(info.value)
