"""The object library grasps are synthesised on (train) and evaluated on (val).

GRAB's objects cannot be fetched here, so training grasps are made on objects of two
kinds, at sizes a hand holds:

- procedural families (boxes, cylinders, spheres, cones, capsules, tori, bottles and
  other lathed profiles, mugs with handles, handled tools, superquadrics, thin plates),
  each randomised in proportions and size from a seed by :func:`make_object`;
- the random blobs in ``pybullet_data/random_urdfs`` (999 of its 1000: one file is
  all NaN), each scaled so its largest side is between 4 and 25 cm (drawn from its
  index).

Two-hand objects (splits ``two`` and ``two_val``) are the families scaled up to things two
hands carry, 20-60 cm (:data:`TWO_HAND_EXTENT_M`): crates, drums, balls, jugs, pots, sledge
hammers, boards, wheels; plus the long and wide shapes that call for two hands (bars, trays,
basins, :data:`TWO_HAND_FAMILIES`). Their names start with the split: ``two/box/3``.

Validation holds objects the model never trains on: pybullet_data's mug, duck, bunny,
teddy, spheres, torus and toys, plus a procedural set drawn from seeds at and above
:data:`VAL_SEED_START`. :func:`library` enforces the split, so no training list can
ever contain a validation object.

Conventions of every built object: metres, centred on its bounding-box centre, y up
(as glTF, most DCC exports and the preview renderer are). Families are modelled z-up,
like trimesh's primitives and pybullet's random blobs, and turned y-up at the end;
each held-out pybullet file states its own up axis.

Mugs and tools are unions of parts. Concatenating watertight parts gives a mesh that
passes an edge test yet has surfaces inside surfaces, which breaks inside tests and
penetration volumes. trimesh's booleans need manifold3d, which is not a dependency,
so these families are built as a real union instead: signed distance fields of the
parts combined with ``min``, meshed with Open3D's isosurface extraction (Flying
Edges) on a 1.5 mm grid and decimated to about :data:`ISO_FACES` faces (quadric
decimation keeps it closed; the volume changes by well under 1 %). Sharp edges come
out slightly bevelled, as on real mugs and tools.
"""

from __future__ import annotations

import functools
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data
import trimesh

from cgen_tool.objects.loading import load_object
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ObjectMesh

TRAIN_SEEDS_PER_FAMILY = 100
VAL_SEED_START = 100_000
VAL_SEEDS_PER_FAMILY = 8
RANDOM_URDF_EXTENT_M = (0.04, 0.25)
# random_urdfs whose file cannot be used: 168.obj has only NaN vertices (pybullet_data 3.2).
BROKEN_RANDOM_URDFS = frozenset({168})
TWO_HAND_SEEDS_PER_FAMILY = 40           # train split: 14 families x 40 objects
TWO_HAND_VAL_SEEDS_PER_FAMILY = 3
TWO_HAND_EXTENT_M = (0.20, 0.60)         # largest side of a two-hand object
TWO_HAND_EXTENT_OF = {"bar": (0.30, 0.60), "sphere": (0.20, 0.45), "torus": (0.25, 0.45)}
# One-hand families that, scaled up, are still things people carry with both hands.
TWO_HAND_SCALED = ("box", "cylinder", "sphere", "bottle", "revolved", "mug", "tool", "plate", "torus",
                   "capsule", "superquadric")
SECTIONS = 48            # segments around revolved shapes
ISO_STEP = 0.0015         # grid spacing (m) for union-built shapes: a third of the thinnest wall
ISO_FACES = 16_000       # faces those shapes are decimated to

# z-up -> y-up: a rotation of -90° about x, (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# pybullet_data's held-out objects: (name, path under pybullet_data, largest side in
# metres, the file's up axis). Sizes follow the package's own URDF scales where they give
# a hand-held object, and otherwise a plausible size for the thing (a 2 m tray or a 1 m
# ball is not grasped). Up axes were checked by rendering: most of these files are y-up.
VAL_FILES: tuple[tuple[str, str, float, str], ...] = (
    ("mug", "objects/mug.obj", 0.122, "z"),
    ("duck", "duck.obj", 0.083, "y"),
    ("bunny", "bunny.obj", 0.12, "y"),
    ("teddy", "teddy2_VHACD_CHs.obj", 0.093, "y"),
    ("torus", "torus/torus_textured.obj", 0.12, "y"),
    ("sphere", "sphere_smooth.obj", 0.08, "y"),
    ("soccerball", "soccerball.obj", 0.12, "y"),
    ("toy_cube", "toys/cube.obj", 0.087, "y"),
    ("toy_cylinder", "toys/cylinder.obj", 0.116, "y"),
    ("toy_prism", "toys/prism.obj", 0.118, "y"),
    ("toy_concave_box", "toys/concave_box.obj", 0.2, "z"),
    ("toy_shape_sorter", "toys/shape_sorter.obj", 0.2, "y"),
)


@dataclass(frozen=True)
class ObjectSpec:
    """One library entry: a procedural ``family`` and ``seed``, or a file ``path``.

    ``extent`` is the largest side in metres a file asset is scaled to (procedural
    objects take their size from the seed); ``up`` is the file's up axis, ``"z"`` or
    ``"y"``, so that every built object stands y-up.
    """

    name: str
    family: str
    seed: int | None = None
    path: str | None = None
    extent: float | None = None
    up: str = "z"


SPLITS = ("train", "val", "two", "two_val")


# -- shape helpers (z-up, metres) ---------------------------------------------------

def _lathe(radius: np.ndarray, height: np.ndarray, bottom: float, top: float) -> trimesh.Trimesh:
    """Revolve rings of ``radius[i] > 0`` at ``height[i]`` (bottom to top) about z.

    A pole vertex at ``z = bottom`` and one at ``z = top`` close the ends: equal to the
    end ring's height for a flat cap, beyond it for a dome or an apex. Closed by
    construction, so always watertight.
    """
    theta = 2 * np.pi * np.arange(SECTIONS) / SECTIONS
    rings = np.stack([
        radius[:, None] * np.cos(theta), radius[:, None] * np.sin(theta), np.broadcast_to(height[:, None], (len(radius), SECTIONS)),
    ], axis=-1).reshape(-1, 3)
    low, high = len(rings), len(rings) + 1
    vertices = np.concatenate([rings, [[0.0, 0.0, bottom], [0.0, 0.0, top]]])
    k = np.arange(SECTIONS)
    nxt = (k + 1) % SECTIONS
    faces = [np.stack([np.full(SECTIONS, low), nxt, k], axis=1)]                       # bottom fan, facing down
    for i in range(len(radius) - 1):
        a, b = i * SECTIONS + k, i * SECTIONS + nxt
        c, d = a + SECTIONS, b + SECTIONS
        faces += [np.stack([a, b, d], axis=1), np.stack([a, d, c], axis=1)]
    last = (len(radius) - 1) * SECTIONS
    faces.append(np.stack([np.full(SECTIONS, high), last + k, last + nxt], axis=1))   # top fan, facing up
    return trimesh.Trimesh(vertices, np.concatenate(faces), process=True)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _sdf_cylinder(p: np.ndarray, centre, radius: float, half_height: float, axis: int = 2) -> np.ndarray:
    """Signed distance to a capped cylinder along coordinate ``axis``."""
    q = p - np.asarray(centre)
    along = q[..., axis]
    across = np.sqrt(np.sum(np.delete(q, axis, axis=-1) ** 2, axis=-1))
    dr, dz = across - radius, np.abs(along) - half_height
    return np.minimum(np.maximum(dr, dz), 0.0) + np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))


def _sdf_box(p: np.ndarray, centre, half_sides) -> np.ndarray:
    q = np.abs(p - np.asarray(centre)) - np.asarray(half_sides)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _sdf_torus_xz(p: np.ndarray, centre, major: float, minor: float) -> np.ndarray:
    """Signed distance to a torus standing in the xz plane (its axis along y)."""
    q = p - np.asarray(centre)
    return np.hypot(np.hypot(q[..., 0], q[..., 2]) - major, q[..., 1]) - minor


def _isosurface(sdf: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    """Mesh the zero level set of ``sdf`` (negative inside) within the box ``lo``..``hi``, decimated.

    The grid gets two empty cells of margin so the surface never touches its border
    (which would leave it open). Values within a thousandth of a cell of zero are
    pushed off it: a surface passing a hair from a grid point makes Flying Edges emit
    vertices closer together than trimesh's merge tolerance, and merging them pinches
    the mesh into a non-manifold one.
    """
    import open3d as o3d   # here, not at the top: listing the library must not need Open3D's native libraries

    step = ISO_STEP
    origin = lo - 2 * step
    counts = np.ceil((hi - lo) / step).astype(int) + 5
    axes = [origin[i] + step * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)            # [X, Y, Z, 3]
    values = sdf(grid) / step
    values = np.where(np.abs(values) < 1e-3, np.where(values < 0, -1e-3, 1e-3), values)
    volume = np.ascontiguousarray(values.transpose(2, 1, 0), np.float32)   # Open3D indexes [z, y, x]
    mesh = o3d.t.geometry.TriangleMesh.create_isosurfaces(o3d.core.Tensor(volume), [0.0])
    vertices = mesh.vertex.positions.numpy().astype(np.float64) * step + origin
    faces = mesh.triangle.indices.numpy().astype(np.int64)[:, ::-1]        # outward for negative-inside fields
    full = trimesh.Trimesh(vertices, faces, process=True)
    if len(full.faces) <= ISO_FACES:
        return full
    dense = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(full.vertices), o3d.utility.Vector3iVector(full.faces))
    coarse = dense.simplify_quadric_decimation(target_number_of_triangles=ISO_FACES)
    decimated = trimesh.Trimesh(np.asarray(coarse.vertices), np.asarray(coarse.triangles), process=True)
    return decimated if decimated.is_watertight else full


# -- families ------------------------------------------------------------------------

def _box(rng: np.random.Generator) -> trimesh.Trimesh:
    longest = rng.uniform(0.05, 0.22)
    sides = np.maximum([longest, *(longest * rng.uniform(0.25, 1.0, 2))], 0.02)
    return trimesh.creation.box(extents=rng.permutation(sides))


def _cylinder(rng: np.random.Generator) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=rng.uniform(0.015, 0.05), height=rng.uniform(0.04, 0.25), sections=SECTIONS)


def _sphere(rng: np.random.Generator) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.02, 0.07))


def _cone(rng: np.random.Generator) -> trimesh.Trimesh:
    """A cone or, with a top radius, a frustum."""
    base, height, top_ratio = rng.uniform(0.02, 0.06), rng.uniform(0.05, 0.2), rng.uniform(0.0, 0.7)
    if top_ratio < 0.15:
        return _lathe(np.array([base]), np.array([0.0]), 0.0, height)
    return _lathe(np.array([base, base * top_ratio]), np.array([0.0, height]), 0.0, height)


def _capsule(rng: np.random.Generator) -> trimesh.Trimesh:
    return trimesh.creation.capsule(height=rng.uniform(0.02, 0.16), radius=rng.uniform(0.015, 0.045))


def _torus(rng: np.random.Generator) -> trimesh.Trimesh:
    major = rng.uniform(0.03, 0.08)
    minor = rng.uniform(0.006, min(0.025, 0.5 * major))
    return trimesh.creation.torus(major, minor, major_sections=SECTIONS, minor_sections=24)


def _bottle(rng: np.random.Generator) -> trimesh.Trimesh:
    """Body, smooth shoulder, neck; a small bevel at the base."""
    body_r, body_h = rng.uniform(0.025, 0.045), rng.uniform(0.07, 0.16)
    shoulder_h, neck_h = rng.uniform(0.015, 0.045), rng.uniform(0.015, 0.05)
    neck_r = max(body_r * rng.uniform(0.25, 0.5), 0.009)
    z = np.linspace(0.0, body_h + shoulder_h + neck_h, 64)
    r = body_r + (neck_r - body_r) * _smoothstep((z - body_h) / shoulder_h)
    r *= 0.85 + 0.15 * _smoothstep(z / (0.15 * body_r))
    return _lathe(r, z, 0.0, z[-1])


def _revolved(rng: np.random.Generator) -> trimesh.Trimesh:
    """A lathed random smooth profile (vases, handles, knobs), flat-bottomed, sometimes domed."""
    height, mean_r = rng.uniform(0.06, 0.24), rng.uniform(0.02, 0.05)
    t = np.linspace(0.0, 1.0, 48)
    harmonics = np.arange(1, 4)
    amplitude = rng.uniform(-0.3, 0.3, 3) / harmonics
    phase = rng.uniform(0.0, 2 * np.pi, 3)
    wave = (amplitude[:, None] * np.sin(harmonics[:, None] * np.pi * t + phase[:, None])).sum(axis=0)
    r = np.clip(mean_r * (1.0 + wave), max(0.3 * mean_r, 0.006), 1.8 * mean_r)
    dome = rng.uniform(0.0, 0.8) * r[-1]
    return _lathe(r, t * height, 0.0, height + dome)


def _mug(rng: np.random.Generator) -> trimesh.Trimesh:
    """A hollow cylindrical cup with a torus-segment handle, as one true union."""
    radius, height = rng.uniform(0.03, 0.048), rng.uniform(0.07, 0.12)
    wall, base = rng.uniform(0.004, 0.007), rng.uniform(0.005, 0.01)
    tube = rng.uniform(0.005, 0.009)
    loop = min(rng.uniform(0.25, 0.38) * height, 0.45 * height - tube)
    half = height / 2

    def sdf(p: np.ndarray) -> np.ndarray:
        outer = _sdf_cylinder(p, (0.0, 0.0, 0.0), radius, half)
        cavity = _sdf_cylinder(p, (0.0, 0.0, base + half), radius - wall, half)   # open above the rim
        handle = np.maximum(_sdf_torus_xz(p, (radius, 0.0, 0.0), loop, tube), -outer)
        return np.minimum(np.maximum(outer, -cavity), handle)

    reach = radius + loop + tube
    return _isosurface(sdf, np.array([-radius, -radius, -half]), np.array([reach, radius, half]))


def _tool(rng: np.random.Generator) -> trimesh.Trimesh:
    """A cylindrical handle with a hammer, mallet or paddle head at its top."""
    grip_r, length = rng.uniform(0.01, 0.018), rng.uniform(0.08, 0.18)
    top = length / 2
    kind = rng.integers(3)
    if kind == 0:     # hammer: a box across the top
        half_sides = np.array([rng.uniform(0.035, 0.065), rng.uniform(0.01, 0.018), rng.uniform(0.01, 0.018)])
        centre = np.array([0.0, 0.0, top + 0.5 * half_sides[2]])

        def head(p: np.ndarray) -> np.ndarray:
            return _sdf_box(p, centre, half_sides)
    elif kind == 1:   # mallet: a cylinder across the top
        head_r, head_half = rng.uniform(0.02, 0.035), rng.uniform(0.03, 0.06)
        half_sides = np.array([head_half, head_r, head_r])
        centre = np.array([0.0, 0.0, top + 0.5 * head_r])

        def head(p: np.ndarray) -> np.ndarray:
            return _sdf_cylinder(p, centre, head_r, head_half, axis=0)
    else:             # paddle or spatula: a thin blade continuing the handle
        half_sides = np.array([rng.uniform(0.025, 0.045), rng.uniform(0.0025, 0.004), rng.uniform(0.02, 0.045)])
        centre = np.array([0.0, 0.0, top + half_sides[2] - grip_r])

        def head(p: np.ndarray) -> np.ndarray:
            return _sdf_box(p, centre, half_sides)

    def sdf(p: np.ndarray) -> np.ndarray:
        return np.minimum(_sdf_cylinder(p, (0.0, 0.0, 0.0), grip_r, top), head(p))

    lo = np.minimum([-grip_r, -grip_r, -top], centre - half_sides)
    hi = np.maximum([grip_r, grip_r, top], centre + half_sides)
    return _isosurface(sdf, lo, hi)


def _superquadric(rng: np.random.Generator) -> trimesh.Trimesh:
    """A superellipsoid: boxy to pinched by its two exponents, star-shaped, so an icosphere maps onto it."""
    a, b, c = rng.uniform(0.02, 0.08, 3)
    e1, e2 = rng.uniform(0.3, 1.6, 2)
    sphere = trimesh.creation.icosphere(subdivisions=4)
    u = sphere.vertices
    inside = (np.abs(u[:, 0] / a) ** (2 / e2) + np.abs(u[:, 1] / b) ** (2 / e2)) ** (e2 / e1) + np.abs(u[:, 2] / c) ** (2 / e1)
    # The implicit function is homogeneous of degree 2 / e1, so scaling a direction by
    # inside ** (-e1 / 2) puts it exactly on the surface.
    return trimesh.Trimesh(u * inside[:, None] ** (-e1 / 2), sphere.faces, process=True)


def _plate(rng: np.random.Generator) -> trimesh.Trimesh:
    """A thin rectangular board or a disc."""
    thickness = rng.uniform(0.004, 0.015)
    if rng.random() < 0.5:
        width = rng.uniform(0.06, 0.25)
        return trimesh.creation.box(extents=[width, width * rng.uniform(0.4, 1.0), thickness])
    return trimesh.creation.cylinder(radius=rng.uniform(0.03, 0.12), height=thickness, sections=64)


def _bar(rng: np.random.Generator) -> trimesh.Trimesh:
    """A long round or square rod (a pole, a bar, a beam), modelled 1 m long: 30-60 cm long
    (:data:`TWO_HAND_EXTENT_OF`), it is 1.5-6 cm thick."""
    radius = rng.uniform(0.05, 0.1) / 2
    if rng.random() < 0.6:
        return trimesh.creation.cylinder(radius=radius, height=1.0, sections=SECTIONS)
    return trimesh.creation.box(extents=[2 * radius, 2 * radius * rng.uniform(0.7, 1.0), 1.0])


def _tray(rng: np.random.Generator) -> trimesh.Trimesh:
    """A flat tray with a raised rim all round, modelled 12 cm long (scaled up later)."""
    length, width = 0.12, 0.12 * rng.uniform(0.5, 0.9)
    base, wall, rim = rng.uniform(0.003, 0.005), rng.uniform(0.003, 0.005), rng.uniform(0.008, 0.02)
    outer = np.array([length / 2, width / 2, (base + rim) / 2])
    inner = outer - np.array([wall, wall, 0.0])

    def sdf(p: np.ndarray) -> np.ndarray:
        solid = _sdf_box(p, (0.0, 0.0, 0.0), outer)
        cavity = _sdf_box(p, (0.0, 0.0, base + outer[2]), inner + np.array([0.0, 0.0, outer[2]]))
        return np.maximum(solid, -cavity)

    return _isosurface(sdf, -outer, outer)


def _basin(rng: np.random.Generator) -> trimesh.Trimesh:
    """A bowl or basin: a spherical shell cut off above, with a flat foot, modelled 12 cm wide."""
    radius = 0.06
    wall = rng.uniform(0.003, 0.005)
    cut = radius * rng.uniform(0.0, 0.5)                 # rim height above the sphere's centre
    foot = -radius * rng.uniform(0.6, 0.85)              # flat bottom

    foot_radius = float(np.sqrt(radius**2 - foot**2))

    def sdf(p: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(p, axis=-1)
        shell = np.maximum(np.maximum(r - radius, radius - wall - r), p[..., 2] - cut)
        bottom = np.maximum(_sdf_cylinder(p, (0.0, 0.0, foot + wall / 2), foot_radius, wall / 2), r - radius)
        return np.maximum(np.minimum(shell, bottom), foot - p[..., 2])

    return _isosurface(sdf, np.array([-radius, -radius, foot]), np.array([radius, radius, cut]))


FAMILIES: dict[str, Callable[[np.random.Generator], trimesh.Trimesh]] = {
    "box": _box,
    "cylinder": _cylinder,
    "sphere": _sphere,
    "cone": _cone,
    "capsule": _capsule,
    "torus": _torus,
    "bottle": _bottle,
    "revolved": _revolved,
    "mug": _mug,
    "tool": _tool,
    "superquadric": _superquadric,
    "plate": _plate,
}
# Shapes only two-hand objects have (kept apart, so that the one-hand splits never change).
TWO_HAND_FAMILIES: dict[str, Callable[[np.random.Generator], trimesh.Trimesh]] = {
    "bar": _bar,
    "tray": _tray,
    "basin": _basin,
}
# Every procedural family is closed by construction; file assets are only as closed as
# their authors made them (build_object still closes what it cheaply can).
WATERTIGHT_FAMILIES = frozenset(FAMILIES) | frozenset(TWO_HAND_FAMILIES)


# -- building --------------------------------------------------------------------------

def make_object(family: str, seed: int) -> ObjectMesh:
    """A procedural object of ``family``; the same ``(family, seed)`` always gives the same mesh."""
    build = FAMILIES.get(family) or TWO_HAND_FAMILIES.get(family)
    if build is None:
        raise CgenError(f"unknown object family {family!r}; use one of {', '.join([*FAMILIES, *TWO_HAND_FAMILIES])}")
    # Mixing the family into the seed keeps families with the same seed independent.
    rng = np.random.default_rng([seed, zlib.crc32(family.encode())])
    mesh = _finished(build(rng))
    return ObjectMesh(f"{family}_{seed}", mesh.vertices, mesh.faces, source=f"procedural:{family}:{seed}")


def build_object(spec: ObjectSpec) -> ObjectMesh:
    """The mesh of a library entry; a file that cannot be read raises :class:`CgenError` naming it."""
    if spec.path is None:
        if spec.seed is None:
            raise CgenError(f"{spec.name}: a library entry needs a seed or a path")
        made = make_object(spec.family, spec.seed)
        if spec.extent is None:
            return made
        factor = spec.extent / float(np.ptp(made.vertices, axis=0).max())
        return ObjectMesh(spec.name.replace("/", "_"), made.vertices * factor, made.faces, source=made.source)
    loaded = load_object(spec.path, units="m", check_size=spec.extent is None)
    mesh = trimesh.Trimesh(loaded.mesh.vertices, loaded.mesh.faces, process=False)
    factor = 1.0
    if spec.extent is not None:
        factor = spec.extent / float(mesh.extents.max())
        mesh.apply_scale(factor)
    if not mesh.is_watertight:
        _close_holes(mesh)
    mesh = _finished(mesh, z_up=spec.up == "z")
    return ObjectMesh(spec.name.replace("/", "_"), mesh.vertices, mesh.faces, source=spec.path, scale_to_metres=factor)


def _close_holes(mesh: trimesh.Trimesh) -> None:
    """Fan-fill boundary loops when that closes the mesh, e.g. the open ends of a mug's handle.

    Only for library files, whose objects are meant to be solid; a user's open bowl
    must stay open, so :func:`load_object` never does this.
    """
    filled = mesh.copy()
    trimesh.repair.fill_holes(filled, use_fan=True)
    if filled.is_watertight:
        mesh.vertices, mesh.faces = filled.vertices, filled.faces


def _finished(mesh: trimesh.Trimesh, z_up: bool = True) -> trimesh.Trimesh:
    """Turn y-up (when modelled z-up), centre on the bounding box, orient faces outwards when closed."""
    if z_up:
        mesh.vertices = mesh.vertices @ Z_UP_TO_Y_UP.T
    mesh.vertices = mesh.vertices - 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    if mesh.is_watertight:
        trimesh.repair.fix_normals(mesh, multibody=True)
    return mesh


# -- the library -------------------------------------------------------------------------

def library(split: str) -> list[ObjectSpec]:
    """The object list of ``split``: ``"train"`` or ``"val"`` (one hand), ``"two"`` or
    ``"two_val"`` (two hands). A split's training and validation lists never share an object."""
    if split in ("two", "two_val"):
        return _two_hand_specs(split)
    if split == "val":
        return _val_specs()
    if split == "train":
        held_out = {s.path for s in _val_specs() if s.path is not None}
        train = [ObjectSpec(f"{f}/{seed}", f, seed=seed) for f in FAMILIES for seed in range(TRAIN_SEEDS_PER_FAMILY)]
        train += [s for s in _random_urdf_specs() if s.path not in held_out]
        return train
    raise CgenError(f"unknown split {split!r}; use {', '.join(SPLITS)}")


def library_entry(name: str) -> ObjectSpec | None:
    """The library object called ``name`` (``bottle/7``, ``pybullet/mug``), from either split."""
    return _entries().get(name)


@functools.lru_cache(maxsize=1)
def _entries() -> dict[str, ObjectSpec]:
    # Listing the library reads the random_urdfs folder: once per process, not per object.
    return {s.name: s for split in SPLITS for s in library(split)}


def _val_specs() -> list[ObjectSpec]:
    root = Path(pybullet_data.getDataPath())
    specs = [
        ObjectSpec(f"pybullet/{name}", "pybullet", path=str(root / rel), extent=extent, up=up)
        for name, rel, extent, up in VAL_FILES
    ]
    seeds = range(VAL_SEED_START, VAL_SEED_START + VAL_SEEDS_PER_FAMILY)
    return specs + [ObjectSpec(f"{f}/{seed}", f, seed=seed) for f in FAMILIES for seed in seeds]


def _two_hand_specs(split: str) -> list[ObjectSpec]:
    """Two-hand objects: the scaled families and the two-hand shapes, each with a largest side
    drawn from its seed; validation seeds start at :data:`VAL_SEED_START`."""
    if split == "two":
        seeds = range(TWO_HAND_SEEDS_PER_FAMILY)
    else:
        seeds = range(VAL_SEED_START, VAL_SEED_START + TWO_HAND_VAL_SEEDS_PER_FAMILY)
    specs = []
    for family in (*TWO_HAND_SCALED, *TWO_HAND_FAMILIES):
        lo, hi = TWO_HAND_EXTENT_OF.get(family, TWO_HAND_EXTENT_M)
        for seed in seeds:
            extent = float(np.random.default_rng([seed, zlib.crc32(f"two/{family}".encode())]).uniform(lo, hi))
            specs.append(ObjectSpec(f"{split}/{family}/{seed}", family, seed=seed, extent=round(extent, 4)))
    return specs


def _random_urdf_specs() -> list[ObjectSpec]:
    """The usable blobs of ``random_urdfs/NNN/NNN.obj``, each with a largest side drawn from its index."""
    root = Path(pybullet_data.getDataPath()) / "random_urdfs"
    specs = []
    for path in sorted(root.glob("[0-9][0-9][0-9]/[0-9][0-9][0-9].obj")):
        index = int(path.stem)
        if index in BROKEN_RANDOM_URDFS:
            continue
        extent = float(np.random.default_rng([index, zlib.crc32(b"random_urdf")]).uniform(*RANDOM_URDF_EXTENT_M))
        specs.append(ObjectSpec(f"random_urdf/{path.stem}", "random_urdf", seed=index, path=str(path), extent=extent))
    return specs


def family_counts(specs: list[ObjectSpec]) -> dict[str, int]:
    """Entries per family, in the order families first appear."""
    return dict(Counter(s.family for s in specs))


def spread_over_families(specs: list[ObjectSpec], n: int) -> list[ObjectSpec]:
    """``n`` entries taken round-robin over the families, so a sample shows the variety."""
    by_family: dict[str, list[ObjectSpec]] = {}
    for spec in specs:
        by_family.setdefault(spec.family, []).append(spec)
    queues = list(by_family.values())
    chosen: list[ObjectSpec] = []
    depth = 0
    while len(chosen) < n and any(depth < len(q) for q in queues):
        chosen += [q[depth] for q in queues if depth < len(q)][: n - len(chosen)]
        depth += 1
    return chosen
