"""Loading users' object assets into metres, with checks that fail early and say why.

Artists bring OBJ, PLY, STL, OFF, glTF and USD files modelled in whatever units their
package uses. Research code assumes metres and fails silently on a mug modelled in
millimetres (a 120 m mug gets no grasp, and no error either), so every asset passes
through :func:`load_object`, which

- reads the file (trimesh for the mesh formats, ``pxr`` for USD) into one triangle
  mesh, with scene node / prim world transforms applied;
- rejects what the pipeline cannot use with a one-line :class:`CgenError` naming the
  file: missing, unknown format, unreadable, empty, NaN or infinite coordinates,
  face indices out of range, too many faces, zero area or a flat bounding box;
- converts to metres: ``units`` when given, else USD's ``metersPerUnit`` when the stage
  declares it, else a size rule (see :func:`detect_units`), and says what it assumed;
- stands the object up in the tool's Y-up frame: ``up`` when given, else USD's ``upAxis``
  when the stage declares it, else +Y (glTF's convention, and OBJ's, PLY's and STL's most
  common one); a Z-up asset is turned by -90 degrees about X, so its +Z becomes +Y and the
  drop test's "down" is the object's own;
- merges duplicate vertices (UV seams split them in most files) and drops degenerate
  and duplicate faces, so that closed assets test as closed; open or non-manifold
  assets still load, with a warning in the note, because artists' assets often are.

The asset is otherwise kept in its own frame (no centring): grasps are exported back into
the artist's scene and must line up with the object there, and the export presets turn the
tool's Y-up frame into the target's up axis.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from cgen_tool.core.errors import CgenError, folded_native_warnings, one_line
from cgen_tool.core.geometry import joined_meshes
from cgen_tool.core.types import ObjectMesh

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
TRIMESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
SUPPORTED_SUFFIXES = TRIMESH_SUFFIXES + USD_SUFFIXES

# A hand-held object is between 1 cm and 1 m across, typically about a mug's 12 cm.
# Unit detection picks, of the units that put the asset's largest extent in that
# range, the one that puts it nearest (by ratio) to the typical size: an extent of
# 10-100 fits both cm and mm, and "first fit" read every mm object under 10 cm as cm,
# ten times too big; the nearest-ratio rule reads up to ~38 as cm and above as mm.
PLAUSIBLE_EXTENT_M = (0.01, 1.0)
TYPICAL_EXTENT_M = 0.12
# Outside this a hand cannot grasp the object at all (a 1 km object made the contact map
# empty, a 0.5 mm one made nonsense): an error naming the file and the units, not a warning.
GRASPABLE_EXTENT_M = (0.001, 10.0)
DETECTABLE_UNITS = ("m", "cm", "mm")
# The rotation that stands an asset up in the tool's Y-up frame, by the axis that is up in the
# file: its rows map file coordinates (x, y, z) to the tool's.
UP_AXES: dict[str, np.ndarray] = {
    "y": np.eye(3),
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),     # +z -> +y
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),   # -y -> +y
    "-z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),    # -z -> +y
}
# Below this ratio of smallest to largest bounding-box side the asset is flat: no
# volume to grasp, and inside tests are meaningless.
FLAT_RATIO = 1e-6


@dataclass
class LoadedObject:
    """An asset in metres, with what was assumed about it.

    ``units`` is the unit the file was read in (``"m"``, ``"cm"``, ``"mm"``, ``"in"``, or
    ``"<factor> m"`` for a USD stage with another ``metersPerUnit``); ``detected`` says
    whether that was guessed from the size; ``note`` is a one-line summary for the user
    (units assumed, repairs, warnings).
    """

    mesh: ObjectMesh
    units: str
    detected: bool
    note: str
    is_watertight: bool
    up: str = "y"       # the axis that was up in the file (the tool's frame is Y-up)


def load_object(path: str | os.PathLike, units: str | None = None, max_faces: int = 1_000_000,
                check_size: bool = True, up: str | None = None) -> LoadedObject:
    """Read an object asset into metres, standing up in the tool's Y-up frame; raise
    :class:`CgenError` naming the file on bad input.

    ``units`` is one of ``m``, ``cm``, ``mm``, ``in``, or None to use the file's own
    declaration (USD) or else the size rule of :func:`detect_units`. ``up`` is the file's up
    axis (``y``, ``z``, ``-y``, ``-z``), or None for the stage's ``upAxis`` (USD) or else
    ``y``. An object no hand can grasp in those units (:data:`GRASPABLE_EXTENT_M`) is an
    error unless ``check_size`` is off (for a caller that rescales it, as the object
    library does).
    """
    path = Path(path)
    if units is not None and units not in UNITS:
        raise CgenError(f"{path}: unknown units {units!r}; use one of {', '.join(UNITS)}")
    if up is not None and up not in UP_AXES:
        raise CgenError(f"{path}: unknown up axis {up!r}; use one of {', '.join(UP_AXES)}")
    if not path.exists():
        raise CgenError(f"{path}: file not found")
    if not path.is_file():
        raise CgenError(f"{path}: not a file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise CgenError(
            f"{path}: unsupported object format {suffix or '(no suffix)'!r}; use one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    declared_up = None
    if suffix in USD_SUFFIXES:
        vertices, faces, declared, declared_up = _read_usd(path, max_faces)
    else:
        vertices, faces, declared = *_read_trimesh(path, max_faces), None
    extent = _checked_extent(path, vertices, faces, max_faces)

    notes: list[str] = []
    if units is not None:
        unit_name, scale, detected = units, UNITS[units], False
        notes.append(f"units: {units} (given)")
    elif declared is not None:
        scale, detected = declared, False
        unit_name = next((name for name, s in UNITS.items() if np.isclose(s, declared)), f"{declared:g} m")
        notes.append(f"units: {unit_name} (the stage's metersPerUnit)")
    else:
        unit_name, unit_note = detect_units(extent)
        scale, detected = UNITS[unit_name], True
        notes.append(unit_note)

    size_m = extent * scale
    low, high = GRASPABLE_EXTENT_M
    read_as = f"read in {unit_name}" + (" (the stage's metersPerUnit)" if declared is not None and units is None else "")
    if check_size and not (low <= size_m <= high):
        raise CgenError(f"{path}: the object is {size_m:.3g} m across {read_as}; a hand grasps objects of "
                        f"{low * 1000:g} mm to {high:g} m: check the units (--units)")
    if check_size and not detected and not (PLAUSIBLE_EXTENT_M[0] <= size_m <= PLAUSIBLE_EXTENT_M[1]):
        notes.append(f"warning: the object is {size_m * 100:.3g} cm across {read_as}, unusual for a hand-held "
                     "object; check the units")
    axis = up or declared_up or "y"
    if up is not None:
        notes.append(f"up: {up} (given)")
    elif declared_up is not None:
        notes.append(f"up: {declared_up} (the stage's upAxis)")
    mesh = _cleaned(path, vertices @ UP_AXES[axis].T * scale, faces)
    watertight = bool(mesh.is_watertight)
    if watertight:
        trimesh.repair.fix_normals(mesh, multibody=True)     # consistent winding, each body facing outwards
    else:
        notes.append("warning: open or non-manifold mesh; inside tests and penetration volumes are approximate")
    obj = ObjectMesh(
        name=path.stem,
        vertices=np.asarray(mesh.vertices, np.float64),
        faces=np.asarray(mesh.faces, np.int64),
        source=str(path),
        scale_to_metres=scale,
        up_axis=axis,
    )
    return LoadedObject(mesh=obj, units=unit_name, detected=detected, note="; ".join(notes), is_watertight=watertight,
                        up=axis)


def detect_units(extent: float) -> tuple[str, str]:
    """``(unit, note)`` for an asset whose largest extent is ``extent`` file units.

    The rule: of m, cm, mm, those that put the extent between 1 cm and 1 m, the one
    nearest by ratio to a typical 12 cm. An extent that fits none is read in m when
    tiny and in mm when huge, and the note says the size is implausible either way.
    """
    low, high = PLAUSIBLE_EXTENT_M
    fits = [unit for unit in DETECTABLE_UNITS if low <= extent * UNITS[unit] <= high]
    if fits:
        unit = min(fits, key=lambda u: abs(np.log(extent * UNITS[u] / TYPICAL_EXTENT_M)))
        size = extent * UNITS[unit] * 100
        return unit, f"units: assumed {unit} (largest extent {extent:g} file units = {size:.3g} cm); pass units to override"
    unit = "m" if extent * UNITS["m"] < low else "mm"
    size = extent * UNITS[unit] * 100
    return unit, (
        f"units: assumed {unit}, but the object is {size:.3g} cm across, implausible for a hand-held object; pass units to override"
    )


def sample_surface(mesh: ObjectMesh, n: int = 2048, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(points [n, 3], normals [n, 3])``: area-weighted uniform samples on the surface.

    Seeded, so the object points a contact map refers to are reproducible; normals are
    the unit face normals (outwards for a watertight mesh from :func:`load_object`).
    """
    vertices = np.asarray(mesh.vertices, np.float64)
    triangles = vertices[np.asarray(mesh.faces, np.int64)]                          # [F, 3, 3]
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    doubled_area = np.linalg.norm(cross, axis=1)
    if not doubled_area.sum() > 0:
        raise CgenError(f"{mesh.source or mesh.name}: cannot sample a surface of zero area")
    rng = np.random.default_rng(seed)
    cumulative = np.cumsum(doubled_area)
    chosen = np.searchsorted(cumulative, rng.random(n) * cumulative[-1], side="right")
    chosen = np.minimum(chosen, len(cumulative) - 1)
    # Uniform barycentric coordinates by folding the unit square onto the triangle.
    u, v = rng.random(n), rng.random(n)
    fold = u + v > 1.0
    u[fold], v[fold] = 1.0 - u[fold], 1.0 - v[fold]
    a, b, c = triangles[chosen, 0], triangles[chosen, 1], triangles[chosen, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    normals = cross[chosen] / doubled_area[chosen, None]
    return points, normals


# -- readers: each returns raw (vertices [V, 3] float64, faces [F, 3] int64) in file units --

def _read_trimesh(path: Path, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Mesh formats through trimesh; a scene becomes one mesh with node transforms applied."""
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:   # trimesh raises anything from ValueError to struct.error on bad bytes
        raise CgenError(f"{path}: cannot read {path.suffix.lower()[1:].upper()} file ({one_line(exc)})") from exc
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    else:
        parts = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    _check_face_count(path, sum(len(p.faces) for p in parts), max_faces)
    return _concatenate(path, [(np.asarray(p.vertices, np.float64), np.asarray(p.faces, np.int64)) for p in parts])


def _read_usd(path: Path, max_faces: int) -> tuple[np.ndarray, np.ndarray, float | None, str | None]:
    """Every rendered ``UsdGeom.Mesh`` in world space, polygons fan-triangulated.

    Also returns the stage's ``metersPerUnit`` when it is authored (None otherwise:
    USD's fallback of centimetres is too often wrong for exported assets to trust), and its
    ``upAxis`` as ``y`` or ``z`` when authored (None otherwise).
    Guide and proxy meshes and invisible prims are skipped: they are not the object.
    """
    from pxr import Usd, UsdGeom

    try:
        with folded_native_warnings(str(path)):
            stage = Usd.Stage.Open(str(path))
    except Exception as exc:   # pxr raises Tf.ErrorException with a multi-line message
        raise CgenError(f"{path}: cannot read USD stage ({one_line(exc)})") from exc
    if stage is None:
        raise CgenError(f"{path}: cannot read USD stage")
    time = Usd.TimeCode.EarliestTime()
    parts: list[tuple[np.ndarray, np.ndarray]] = []
    n_triangles = 0
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible or imageable.ComputePurpose() in (
            UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy,
        ):
            continue
        geom = UsdGeom.Mesh(prim)
        points = np.asarray(geom.GetPointsAttr().Get(time) or [], np.float64).reshape(-1, 3)
        counts = np.asarray(geom.GetFaceVertexCountsAttr().Get(time) or [], np.int64)
        indices = np.asarray(geom.GetFaceVertexIndicesAttr().Get(time) or [], np.int64)
        if (counts < 3).any():
            raise CgenError(f"{path}: mesh {prim.GetPath()} has faces with fewer than 3 vertices")
        if counts.sum() != len(indices):
            raise CgenError(f"{path}: mesh {prim.GetPath()} has inconsistent faceVertexCounts and faceVertexIndices")
        n_triangles += int((counts - 2).sum())
        _check_face_count(path, n_triangles, max_faces)
        faces = _fan_triangulate(counts, indices)
        world = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), np.float64)
        points = points @ world[:3, :3] + world[3, :3]          # USD matrices act on row vectors
        left_handed = geom.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded
        if left_handed != (np.linalg.det(world[:3, :3]) < 0):
            faces = faces[:, ::-1]
        parts.append((points, faces))
    declared = None
    if stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit):
        declared = float(UsdGeom.GetStageMetersPerUnit(stage))
        if not (np.isfinite(declared) and declared > 0):
            raise CgenError(f"{path}: invalid metersPerUnit {declared:g} in the stage metadata")
    declared_up = None
    if stage.HasAuthoredMetadata(UsdGeom.Tokens.upAxis):
        declared_up = str(stage.GetMetadata(UsdGeom.Tokens.upAxis)).lower()
        if declared_up not in ("y", "z"):
            raise CgenError(f"{path}: invalid upAxis {declared_up!r} in the stage metadata (USD allows Y or Z)")
    return *_concatenate(path, parts), declared, declared_up


def _fan_triangulate(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """``[sum(counts - 2), 3]`` triangles (first, k, k + 1) of each polygon, vectorised."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_tri = counts - 2
    polygon = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)   # 0 .. n_tri-1 per polygon
    first = starts[polygon]
    return np.stack([indices[first], indices[first + k + 1], indices[first + k + 2]], axis=1)


def _concatenate(path: Path, parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One vertex and face array from several meshes; each part's indices are checked
    against its own vertices, since after the offsets a bad index would silently point
    into the next part."""
    for vertices, faces in parts:
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise CgenError(
                f"{path}: face indices out of range (indices {faces.min()}..{faces.max()} for {len(vertices)} vertices)"
            )
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return joined_meshes(parts)


# -- checks and clean-up ------------------------------------------------------------

def _check_face_count(path: Path, n_faces: int, max_faces: int) -> None:
    if n_faces > max_faces:
        raise CgenError(f"{path}: too many faces ({n_faces:,} > limit {max_faces:,}); decimate the asset first")


def _checked_extent(path: Path, vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> float:
    """The largest bounding-box side of the used vertices, after refusing meshes the pipeline cannot use."""
    if len(faces) == 0 or len(vertices) == 0:
        raise CgenError(f"{path}: no triangle geometry in the file (empty mesh)")
    _check_face_count(path, len(faces), max_faces)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise CgenError(f"{path}: NaN or infinite coordinates in {int(bad.sum())} of {len(vertices)} vertices")
    sides = np.ptp(vertices[np.unique(faces)], axis=0)
    if sides.max() <= 0 or sides.min() <= FLAT_RATIO * sides.max():
        raise CgenError(f"{path}: degenerate mesh: its bounding box has no volume (sides {', '.join(f'{s:g}' for s in sides)})")
    return float(sides.max())


def _cleaned(path: Path, vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """Merge coincident vertices; drop zero-area, duplicate and unused elements; fill tiny holes."""
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise CgenError(f"{path}: degenerate mesh: every face has zero area")
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)     # only single-triangle and quad holes: safe to close
    return mesh


