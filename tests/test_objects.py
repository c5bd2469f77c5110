"""The object library: families build closed, hand-sized and reproducibly; splits stay apart."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from cgen_tool.core.errors import CgenError
from cgen_tool.app.cli import cli
from cgen_tool.objects.library import (
    BROKEN_RANDOM_URDFS,
    FAMILIES,
    RANDOM_URDF_EXTENT_M,
    VAL_FILES,
    VAL_SEED_START,
    WATERTIGHT_FAMILIES,
    ObjectSpec,
    build_object,
    family_counts,
    library,
    make_object,
)

SEEDS = (0, 1, 2)
HAND_SIZE_M = (0.02, 0.30)   # largest side of anything a hand holds here


def _trimesh(mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def _check_graspable(mesh) -> trimesh.Trimesh:
    """Common checks for any built object; returns the trimesh for further ones."""
    assert np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)
    tm = _trimesh(mesh)
    assert HAND_SIZE_M[0] <= tm.extents.max() <= HAND_SIZE_M[1], tm.extents
    assert tm.extents.min() >= 0.003, tm.extents            # even plates have a thickness to pinch
    np.testing.assert_allclose(tm.bounds.mean(axis=0), 0.0, atol=1e-9)   # centred on the bounding box
    return tm


@pytest.fixture(scope="module")
def built() -> dict[tuple[str, int], object]:
    return {(family, seed): make_object(family, seed) for family in FAMILIES for seed in SEEDS}


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_family_builds_hand_sized(built, family):
    for seed in SEEDS:
        tm = _check_graspable(built[family, seed])
        if family in WATERTIGHT_FAMILIES:
            assert tm.is_watertight, (family, seed)
            assert tm.is_winding_consistent and tm.volume > 0, (family, seed)


def test_families_vary_with_the_seed(built):
    for family in FAMILIES:
        sizes = {tuple(np.round(_trimesh(built[family, s]).extents, 6)) for s in SEEDS}
        assert len(sizes) == len(SEEDS), family


def test_same_seed_gives_identical_meshes(built):
    for family in ("box", "bottle", "mug", "superquadric"):
        again = make_object(family, 1)
        np.testing.assert_array_equal(again.vertices, built[family, 1].vertices)
        np.testing.assert_array_equal(again.faces, built[family, 1].faces)


@pytest.mark.parametrize("family, genus", [("mug", 1), ("tool", 0), ("torus", 1)])
def test_unions_are_single_closed_surfaces(built, family, genus):
    """A mug is one surface with one hole (the handle), not a body and a handle overlapping."""
    for seed in SEEDS:
        tm = _trimesh(built[family, seed])
        assert len(tm.split(only_watertight=False)) == 1
        assert tm.euler_number == 2 - 2 * genus


def test_objects_stand_y_up(built):
    """Revolved families are modelled around z and must come out with their axis along y."""
    for seed in SEEDS:
        ext = _trimesh(built["cylinder", seed]).extents
        assert ext[0] == pytest.approx(ext[2], rel=1e-6)


def test_unknown_family_is_refused():
    with pytest.raises(CgenError, match="teapot"):
        make_object("teapot", 0)


# -- splits -------------------------------------------------------------------------------

def test_train_and_val_are_disjoint_and_train_is_large():
    train, val = library("train"), library("val")
    assert len(train) >= 800
    assert not {s.name for s in train} & {s.name for s in val}
    assert not {s.path for s in train if s.path} & {s.path for s in val if s.path}
    assert all(s.seed < VAL_SEED_START for s in train if s.path is None)
    assert all(s.seed >= VAL_SEED_START for s in val if s.path is None)
    assert {Path(s.path).name for s in val if s.path} == {Path(rel).name for _, rel, _, _ in VAL_FILES}
    assert all(Path(s.path).is_file() for s in train + val if s.path)


def test_train_holds_every_family_and_the_usable_random_objects():
    counts = family_counts(library("train"))
    assert counts["random_urdf"] == 1000 - len(BROKEN_RANDOM_URDFS)
    assert set(FAMILIES) <= set(counts)
    assert set(FAMILIES) <= set(family_counts(library("val")))


def test_unknown_split_is_refused():
    with pytest.raises(CgenError, match="test"):
        library("test")


def test_random_objects_are_scaled_into_the_hand_range():
    specs = [s for s in library("train") if s.family == "random_urdf"]
    extents = np.array([s.extent for s in specs])
    assert RANDOM_URDF_EXTENT_M[0] <= extents.min() and extents.max() <= RANDOM_URDF_EXTENT_M[1]
    assert extents.std() > 0.03                      # spread over the range, not one size
    for spec in specs[:3]:
        tm = _check_graspable(build_object(spec))
        assert tm.extents.max() == pytest.approx(spec.extent)


def test_every_random_object_in_train_builds():
    """The whole training list must be usable: synthesis runs for hours and must not die halfway through it."""
    closed = 0
    for spec in (s for s in library("train") if s.family == "random_urdf"):
        mesh = build_object(spec)
        assert np.isfinite(mesh.vertices).all() and len(mesh.faces) > 0, spec.name
        closed += _trimesh(mesh).is_watertight
    assert closed >= 950


def test_held_out_pybullet_objects_build_closed():
    for spec in (s for s in library("val") if s.family == "pybullet"):
        tm = _check_graspable(build_object(spec))
        assert tm.extents.max() == pytest.approx(spec.extent), spec.name
        assert tm.is_watertight, spec.name


def test_held_out_mug_stands_upright():
    mug = next(s for s in library("val") if s.name == "pybullet/mug")
    ext = _trimesh(build_object(mug)).extents
    assert ext[1] == pytest.approx(0.1, abs=1e-3)     # its 10 cm height ends up along y


def test_a_corrupt_library_file_is_reported(tmp_path):
    path = tmp_path / "042.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x00")
    with pytest.raises(CgenError, match="042.ply"):
        build_object(ObjectSpec("random_urdf/042", "random_urdf", seed=42, path=str(path), extent=0.1))


# -- command line --------------------------------------------------------------------------

def test_list_prints_counts_per_family():
    result = CliRunner().invoke(cli, ["objects", "--list", "val"])
    assert result.exit_code == 0, result.output
    val = library("val")
    assert f"val: {len(val)} objects" in result.output
    assert "pybullet" in result.output and "train:" not in result.output


def test_export_writes_objs_and_a_contact_sheet(tmp_path):
    result = CliRunner().invoke(cli, ["objects", "--export", str(tmp_path), "--split", "val", "-n", "3"])
    assert result.exit_code == 0, result.output
    objs = sorted(p.name for p in tmp_path.glob("*.obj"))
    assert len(objs) == 3 and "pybullet_mug.obj" in objs
    assert (tmp_path / "objects_val.png").stat().st_size > 0
    reloaded = trimesh.load(tmp_path / "pybullet_mug.obj", force="mesh")
    assert reloaded.extents.max() == pytest.approx(0.122, rel=1e-4)


def test_isosurface_stays_closed_when_the_surface_passes_near_grid_points():
    """A box whose faces lie a hair off grid planes: Flying Edges then puts the vertices
    of neighbouring edges within merge tolerance of each other, and merging them would
    pinch the surface."""
    from cgen_tool.objects.library import ISO_STEP, _isosurface, _sdf_box

    half = 20 * ISO_STEP + 1e-10
    lo, hi = np.full(3, -half), np.full(3, half)
    mesh = _isosurface(lambda p: _sdf_box(p, (0.0, 0.0, 0.0), (half, half, half)), lo, hi)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx((2 * half) ** 3, rel=0.02)
