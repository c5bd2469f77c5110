"""Grasp quality metrics with the literature's definitions (docs/architecture.md, section 8).

Everything here is a pure function of numpy arrays: vertices ``[V, 3]`` in metres and
triangle faces ``[F, 3]`` (integer vertex indices). Results are in the units the
papers report: volumes in cm³, distances in cm, ratios and AUC in [0, 1].

- physical plausibility: :func:`penetration_volume`, :func:`in_contact` /
  :func:`contact_ratio` / :func:`contact_ratios` (the drop test is in
  :mod:`cgen_tool.measure.physics`);
- grasp type: :func:`grasp_type` (which digits touch, palm contact, thumb opposition,
  straight fingers, the "resting on an open palm" flag); the six-direction hold test is in
  :mod:`cgen_tool.measure.physics`;
- two hands: :func:`hand_hand_penetration` (shared volume, deepest vertex, gap) and
  :func:`keypoint_acceleration` (how smooth a track moves);
- diversity: :func:`diversity` (HALO's K-means cluster evaluation on 21 keypoints);
- recovery from ground-truth maps: :func:`epe_cm`, :func:`auc`, :func:`f_score`,
  :func:`recovery_metrics`;
- :func:`summarise` pools per-object results into an ``overall`` entry.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

M_TO_CM = 100.0
M3_TO_CM3 = 1e6
CONTACT_TOLERANCE_M = 0.002
# Odd number of rays for the parity inside test: a majority vote over 3 rays survives a
# ray grazing an edge, which grid points aligned with a mesh's faces otherwise provoke.
_INSIDE_RAYS = 3
# Points per batch in the penetration grid (bounds memory to a few tens of MB).
_GRID_CHUNK = 1 << 21
# Grid points per block side in inside tests: a block farther from the surface than its
# half-diagonal is wholly inside or outside, so its centre's answer stands for all of it.
_INSIDE_BLOCK = 4


# ----------------------------------------------------------------------------- helpers


def _closed_mesh(vertices: np.ndarray, faces: np.ndarray, role: str) -> trimesh.Trimesh:
    """``[V, 3]`` + ``[F, 3]`` -> a trimesh with coincident vertices merged; ValueError if open."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=True)
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise ValueError(f"{role} mesh is not watertight: inside tests need a closed surface (cap open boundaries)")
    return mesh


def _raycasting_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def _occupancy(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    """``[P, 3]`` metres -> ``[P]`` bool, True where the point is inside the closed mesh."""
    query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_occupancy(query, nsamples=_INSIDE_RAYS).numpy().astype(bool)


# ----------------------------------------------------------------- penetration, contact


def penetration_volume(
    hand_vertices: np.ndarray,
    hand_faces: np.ndarray,
    object_vertices: np.ndarray,
    object_faces: np.ndarray,
    voxel: float = 0.001,
) -> float:
    """Volume shared by the closed hand and the object, in cm³ (HALO's definition).

    The axis-aligned bounding boxes of the two meshes are intersected and sampled with
    a regular grid of spacing ``voxel`` (metres; 1 mm by default) at cell centres; the
    volume is (number of grid points inside both meshes) × voxel³, converted to cm³.
    The error is of the order of (surface area of the overlap) × voxel / 2. Inside tests
    count ray crossings, so where a posed hand passes through itself (a finger through
    the palm) the doubly covered region reads as outside.

    Args:
        hand_vertices: ``[Vh, 3]`` metres. hand_faces: ``[Fh, 3]``; closed (wrist capped).
        object_vertices: ``[Vo, 3]`` metres. object_faces: ``[Fo, 3]``; closed.
        voxel: grid spacing in metres.

    Raises:
        ValueError: if either mesh is not watertight (inside is then undefined).
    """
    return _shared_volume(_closed_mesh(hand_vertices, hand_faces, "hand"),
                          _closed_mesh(object_vertices, object_faces, "object"), voxel)


def _shared_volume(a: trimesh.Trimesh, b: trimesh.Trimesh, voxel: float) -> float:
    """cm³ inside both closed meshes, counted on a grid of spacing ``voxel`` (metres) over
    the intersection of their bounding boxes (see :func:`penetration_volume`)."""
    lo = np.maximum(a.bounds[0], b.bounds[0])
    hi = np.minimum(a.bounds[1], b.bounds[1])
    if np.any(hi <= lo):
        return 0.0
    axes = [np.arange(low + voxel / 2, high, voxel) for low, high in zip(lo, hi)]
    if any(len(axis) == 0 for axis in axes):
        return 0.0
    in_a = _inside_on_grid(_raycasting_scene(a), axes, voxel)
    in_both = _inside_on_grid(_raycasting_scene(b), axes, voxel, wanted=in_a)
    return int(in_both.sum()) * voxel**3 * M3_TO_CM3


def _inside_on_grid(scene: o3d.t.geometry.RaycastingScene, axes: Sequence[np.ndarray], spacing: float,
                    wanted: np.ndarray | None = None, block: int = _INSIDE_BLOCK) -> np.ndarray:
    """Inside test on the grid ``axes[0] × axes[1] × axes[2]`` (spacing ``spacing``):
    ``[nx, ny, nz]`` bool, False wherever ``wanted`` (same shape) is False.

    Points are tested in blocks of ``block``³: a block whose centre lies farther from the
    surface than the block's half-diagonal is not crossed by it and takes the centre's
    answer; only the blocks the surface passes through are tested point by point.
    """
    shape = tuple(len(a) for a in axes)
    if wanted is None:
        wanted = np.ones(shape, dtype=bool)
    padded = np.zeros([-(-n // block) * block for n in shape], dtype=bool)
    padded[: shape[0], : shape[1], : shape[2]] = wanted
    nb = [n // block for n in padded.shape]
    block_wanted = padded.reshape(nb[0], block, nb[1], block, nb[2], block).any(axis=(1, 3, 5))
    # Centre of each block's full extent (a partial block at the end is smaller, never larger).
    centres = [a[0] + spacing * (block * np.arange(m) + (block - 1) / 2) for a, m in zip(axes, nb)]
    ib = np.nonzero(block_wanted)
    block_points = np.stack([centres[k][ib[k]] for k in range(3)], axis=1)
    block_inside = np.zeros(nb, dtype=bool)
    block_near = np.zeros(nb, dtype=bool)
    if len(block_points):
        query = o3d.core.Tensor(np.ascontiguousarray(block_points, dtype=np.float32))
        distance = scene.compute_distance(query).numpy()
        block_inside[ib] = _occupancy(scene, block_points)
        block_near[ib] = distance <= np.sqrt(3.0) * spacing * (block - 1) / 2 + 1e-6
    def per_point(per_block: np.ndarray) -> np.ndarray:
        return per_block.repeat(block, 0).repeat(block, 1).repeat(block, 2)[: shape[0], : shape[1], : shape[2]]
    inside = per_point(block_inside & ~block_near) & wanted
    tested = np.nonzero(per_point(block_near) & wanted)
    for start in range(0, len(tested[0]), _GRID_CHUNK):
        index = tuple(t[start:start + _GRID_CHUNK] for t in tested)
        points = np.stack([axes[k][index[k]] for k in range(3)], axis=1)
        inside[index] = _occupancy(scene, points)
    return inside


def signed_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[N]`` signed distance (metres, negative inside) of ``points [N, 3]`` to the closed mesh
    ``vertices [V, 3]`` + ``faces [F, 3]`` (ValueError if it is open)."""
    scene = _raycasting_scene(_closed_mesh(vertices, faces, "object"))
    query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_signed_distance(query, nsamples=_INSIDE_RAYS).numpy().astype(np.float64)


def contact_distance(hand_vertices: np.ndarray, object_vertices: np.ndarray, object_faces: np.ndarray) -> float:
    """Smallest signed distance (metres) from any hand vertex to the object surface.

    Negative when some hand vertex lies inside the object. ``hand_vertices`` ``[V, 3]``,
    object ``[Vo, 3]`` + ``[Fo, 3]`` closed (ValueError otherwise), all in metres.
    """
    return float(signed_distances(hand_vertices, object_vertices, object_faces).min())


def in_contact(
    hand_vertices: np.ndarray,
    object_vertices: np.ndarray,
    object_faces: np.ndarray,
    tolerance: float = 0.0,
) -> bool:
    """True if at least one hand vertex is inside the object or within ``tolerance`` (metres) of its surface.

    ``hand_vertices`` ``[V, 3]``; object ``[Vo, 3]`` + ``[Fo, 3]``, closed; metres.
    """
    return contact_distance(hand_vertices, object_vertices, object_faces) <= tolerance


Mesh = tuple[np.ndarray, np.ndarray]  # (vertices [V, 3] metres, faces [F, 3])
ContactCase = tuple[np.ndarray, Mesh]  # (hand vertices [V, 3] metres, object mesh)


def contact_ratio(grasps: Sequence[ContactCase], tolerance: float = 0.0) -> float:
    """Share of grasps in contact (see :func:`in_contact`), in [0, 1].

    ``grasps`` holds ``(hand_vertices, (object_vertices, object_faces))`` pairs; HALO's
    strict figure is ``tolerance=0``, GraspTTA uses 5 mm; ``tolerance`` in metres.
    """
    if not grasps:
        raise ValueError("contact_ratio needs at least one grasp")
    return float(np.mean([in_contact(hand, *mesh, tolerance=tolerance) for hand, mesh in grasps]))


def contact_ratios(grasps: Sequence[ContactCase]) -> dict[str, float]:
    """The two figures the evaluation reports: strict (tolerance 0) and within 2 mm.

    Returns ``{"contact_ratio": strict, "contact_ratio_2mm": 2 mm tolerance}``, in [0, 1].
    """
    if not grasps:
        raise ValueError("contact_ratios needs at least one grasp")
    distances = np.array([contact_distance(hand, *mesh) for hand, mesh in grasps])
    return {
        "contact_ratio": float(np.mean(distances <= 0.0)),
        "contact_ratio_2mm": float(np.mean(distances <= CONTACT_TOLERANCE_M)),
    }


# ------------------------------------------------------------------------------- two hands


@dataclass(frozen=True)
class HandHandPenetration:
    """How far two hands are inside each other."""

    volume_cm3: float   # inside both closed hand meshes
    depth_mm: float     # the deepest vertex of either hand inside the other (0 when none is)
    gap_mm: float       # the nearest vertex of either hand to the other: <= 0 touching or inside

    def touching(self, tolerance_m: float = CONTACT_TOLERANCE_M) -> bool:
        return self.gap_mm <= tolerance_m * 1000.0


def hand_hand_penetration(a_vertices: np.ndarray, a_faces: np.ndarray, b_vertices: np.ndarray,
                          b_faces: np.ndarray, voxel: float = 0.001) -> HandHandPenetration:
    """The two hand meshes' shared volume (as :func:`penetration_volume`, ``voxel`` metres),
    deepest vertex inside the other and nearest gap, both ways. Meshes ``[V, 3]`` metres +
    ``[F, 3]``, closed (ValueError otherwise)."""
    a = _closed_mesh(a_vertices, a_faces, "first hand")
    b = _closed_mesh(b_vertices, b_faces, "second hand")
    nearest = min(signed_distances(a_vertices, b_vertices, b_faces).min(),
                  signed_distances(b_vertices, a_vertices, a_faces).min())
    return HandHandPenetration(volume_cm3=_shared_volume(a, b, voxel), depth_mm=max(0.0, -nearest) * 1000.0,
                               gap_mm=nearest * 1000.0)


def keypoint_acceleration(keypoints: np.ndarray, fps: float, present: np.ndarray | None = None) -> float:
    """Mean keypoint acceleration (m/s²) over a track: ``keypoints [F, K, 3]`` metres, second
    differences times ``fps²``, counted where the frame and both neighbours are ``present [F]``.
    NaN for a track with no such frame."""
    keypoints = np.asarray(keypoints, np.float64)
    present = np.ones(len(keypoints), dtype=bool) if present is None else np.asarray(present, dtype=bool)
    valid = present[:-2] & present[1:-1] & present[2:]
    if not valid.any():
        return float("nan")
    second = keypoints[:-2] - 2 * keypoints[1:-1] + keypoints[2:]
    return float(np.linalg.norm(second[valid], axis=-1).mean() * fps ** 2)


# ------------------------------------------------------------------------------ grasp type

# Parts (MANO part indices) of each digit, and the keypoints (16 joints, then the tips in
# thumb, index, middle, ring, pinky order) along each finger: root, middle, last joint, tip.
DIGIT_PARTS = {"thumb": (13, 14, 15), "index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12),
               "pinky": (7, 8, 9)}
FINGER_KEYPOINTS = {"index": (1, 2, 3, 17), "middle": (4, 5, 6, 18), "ring": (10, 11, 12, 19), "pinky": (7, 8, 9, 20)}
PALM_PART = 0
OPPOSITION_MIN_DEG = 90.0    # thumb against a finger: their contact normals at least this far apart
EXTENDED_MAX_DEG = 30.0      # a finger is straight when its first and last bones bend less than this


@dataclass(frozen=True)
class GraspType:
    """What kind of grasp a hand makes on an object: what touches, and whether it opposes."""

    digits_in_contact: tuple[str, ...]   # of thumb, index, middle, ring, pinky
    palm_contact: bool
    thumb_opposition: bool               # the thumb and a finger touching with opposed normals (> 90 degrees)
    fingers_extended: bool               # at least three of the four fingers straight

    @property
    def fingers_in_contact(self) -> int:
        """How many of the four fingers (not the thumb) touch the object."""
        return sum(d != "thumb" for d in self.digits_in_contact)

    @property
    def open_palm(self) -> bool:
        """The object resting on an open palm: palm contact, no thumb, fingers straight."""
        return self.palm_contact and "thumb" not in self.digits_in_contact and self.fingers_extended


def _bend_deg(keypoints: np.ndarray, finger: str) -> float:
    root, middle, last, tip = (keypoints[k] for k in FINGER_KEYPOINTS[finger])
    first, final = middle - root, tip - last
    cosine = first @ final / (np.linalg.norm(first) * np.linalg.norm(final))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def digit_contacts(hand_vertices: np.ndarray, part_labels: np.ndarray, object_vertices: np.ndarray,
                   object_faces: np.ndarray, tolerance: float = CONTACT_TOLERANCE_M
                   ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per digit (``thumb`` ... ``pinky``) and ``palm`` that touches the object (a vertex
    inside it or within ``tolerance`` metres): the closest object points ``[K, 3]`` under its
    touching vertices and the object's outward normals there ``[K, 3]``. On an open object
    surface "inside" is not defined, and touching is being within ``tolerance`` of it."""
    mesh = trimesh.Trimesh(np.asarray(object_vertices, np.float64), np.asarray(object_faces, np.int64), process=True)
    scene = _raycasting_scene(mesh)
    query = o3d.core.Tensor(np.ascontiguousarray(hand_vertices, dtype=np.float32))
    if mesh.is_watertight:
        distance = scene.compute_signed_distance(query, nsamples=_INSIDE_RAYS).numpy()
    else:
        distance = scene.compute_distance(query).numpy()
    touching = distance <= tolerance
    closest = scene.compute_closest_points(query)
    points = closest["points"].numpy().astype(np.float64)
    normals = closest["primitive_normals"].numpy().astype(np.float64)
    labels = np.asarray(part_labels)
    contacts = {}
    for digit, parts in {**DIGIT_PARTS, "palm": (PALM_PART,)}.items():
        mask = touching & np.isin(labels, parts)
        if mask.any():
            contacts[digit] = (points[mask], normals[mask])
    return contacts


def grasp_type(hand_vertices: np.ndarray, part_labels: np.ndarray, keypoints: np.ndarray,
               object_vertices: np.ndarray, object_faces: np.ndarray,
               contacts: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
               tolerance: float = CONTACT_TOLERANCE_M) -> GraspType:
    """Which digits and whether the palm touch the object (:func:`digit_contacts`, unless given
    as ``contacts``), whether the thumb opposes a finger (the mean object normal under the
    thumb's contacts and under a finger's more than 90 degrees apart), and whether the fingers
    are straight. ``hand_vertices [V, 3]``, ``part_labels [V]`` (0..15), ``keypoints [21, 3]``
    (MANO order); metres."""
    if contacts is None:
        contacts = digit_contacts(hand_vertices, part_labels, object_vertices, object_faces, tolerance)
    contact_normal = {}
    for digit, (_, normals) in contacts.items():
        mean = normals.mean(0)
        contact_normal[digit] = mean / max(np.linalg.norm(mean), 1e-12)
    limit = np.cos(np.radians(OPPOSITION_MIN_DEG))
    thumb = contact_normal.get("thumb")
    opposed = thumb is not None and any(thumb @ n < limit for d, n in contact_normal.items() if d not in ("thumb", "palm"))
    straight = sum(_bend_deg(np.asarray(keypoints, np.float64), f) < EXTENDED_MAX_DEG for f in FINGER_KEYPOINTS)
    return GraspType(tuple(d for d in DIGIT_PARTS if d in contacts), "palm" in contacts, bool(opposed), straight >= 3)


# ------------------------------------------------------------------------ wrench quality

WRENCH_FRICTION = 1.0        # friction coefficient of the contact cones (the simulation's is 3)
WRENCH_CONE_EDGES = 6        # edges of each polyhedral friction cone
WRENCH_MAX_CONTACTS = 16     # contact points kept per grasp (evenly by index), for a quick hull


def wrench_frame(object_vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """``(centre [3], reach)`` in metres that :func:`wrench_quality` takes torques about and
    scales them by: the object's vertex centroid and half its bounding box's diagonal.

    >>> centre, reach = wrench_frame(np.array([[0.0, 0.0, 0.0], [0.06, 0.08, 0.0]]))
    >>> centre.tolist(), round(reach, 3)
    ([0.03, 0.04, 0.0], 0.05)
    """
    vertices = np.asarray(object_vertices, np.float64)
    return vertices.mean(0), float(np.linalg.norm(np.ptp(vertices, axis=0))) / 2


def wrench_quality(contacts: dict[str, tuple[np.ndarray, np.ndarray]], centre: np.ndarray, reach: float,
                   friction: float = WRENCH_FRICTION) -> float:
    """The grasp's Ferrari-Canny quality: the radius of the largest ball around the origin
    inside the convex hull of the contact wrenches (unit forces along the edges of each
    contact's friction cone, torques about ``centre`` divided by ``reach`` metres), 0 when
    the hull does not hold the origin (no force closure). A cheap stand-in for the
    six-direction hold: a grasp that resists every wrench resists gravity along every axis.
    ``contacts`` as :func:`digit_contacts` gives them (object points and outward normals)."""
    from scipy.spatial import ConvexHull, QhullError

    if not contacts:
        return 0.0
    points = np.concatenate([p for p, _ in contacts.values()])
    normals = np.concatenate([n for _, n in contacts.values()])
    keep = np.linspace(0, len(points) - 1, min(len(points), WRENCH_MAX_CONTACTS)).round().astype(int)
    points, normals = points[keep], normals[keep] / np.linalg.norm(normals[keep], axis=1, keepdims=True)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    angles = np.arange(WRENCH_CONE_EDGES) * 2 * np.pi / WRENCH_CONE_EDGES
    forces = (-normals[:, None] + friction * (np.cos(angles)[None, :, None] * t1[:, None]
                                              + np.sin(angles)[None, :, None] * t2[:, None]))
    forces /= np.linalg.norm(forces, axis=2, keepdims=True)
    torques = np.cross((points - centre)[:, None], forces) / reach
    wrenches = np.concatenate([forces, torques], 2).reshape(-1, 6)
    try:
        hull = ConvexHull(wrenches)
    except (QhullError, ValueError):    # fewer than 7 independent wrenches: flat in 6-d, no closure
        return 0.0
    offsets = hull.equations[:, -1]     # a.x + b <= 0 inside, |a| = 1: the origin's distance is -b
    return float(max(0.0, -offsets.max()))


# ------------------------------------------------------------------------------ diversity

# Keypoint indices (hand_asset.KEYPOINT_NAMES): wrist, index1, middle1, pinky1.
_WRIST, _INDEX1, _MIDDLE1, _PINKY1 = 0, 1, 4, 7


def canonical_keypoints(keypoints: np.ndarray) -> np.ndarray:
    """Put grasps in the hand's canonical frame: ``[N, 21, 3] -> [N, 21, 3]``, same units.

    Root (joint 0, the wrist) at the origin; +x along the middle finger's root bone
    (joint 0 -> joint 4, middle1); the palm normal, taken as
    ``(index1 - wrist) × (pinky1 - wrist)`` (joints 1 and 7: the widest base across the
    palm, rigid with the wrist in MANO's kinematics), made orthogonal to x and mapped to
    -y, so that a right hand's palm faces -y as in the hand asset; z completes a
    right-handed frame. A left hand's normal flips, so mirror left hands first.
    """
    origin, rotation = _canonical_frame(keypoints)
    return np.einsum("nij,nkj->nki", rotation, np.asarray(keypoints, dtype=np.float64) - origin[:, None])


def _canonical_frame(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(origin [N, 3], rotation [N, 3, 3])`` of :func:`canonical_keypoints`: the wrist, and
    the canonical axes as rows in world coordinates."""
    keypoints = np.asarray(keypoints, dtype=np.float64)
    centred = keypoints - keypoints[:, _WRIST:_WRIST + 1]
    x = centred[:, _MIDDLE1]
    normal = np.cross(centred[:, _INDEX1], centred[:, _PINKY1])
    normal = normal - np.sum(normal * x, -1, keepdims=True) / np.sum(x * x, -1, keepdims=True) * x
    x_len, n_len = np.linalg.norm(x, axis=-1), np.linalg.norm(normal, axis=-1)
    if np.any(x_len < 1e-9) or np.any(n_len < 1e-9):
        raise ValueError("degenerate hand keypoints: the wrist, index1, middle1 and pinky1 do not span a palm")
    x = x / x_len[:, None]
    y = -normal / n_len[:, None]
    rotation = np.stack([x, y, np.cross(x, y)], axis=1)  # rows: canonical axes in world coordinates
    return keypoints[:, _WRIST], rotation


def _kmeans_plus_plus(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each new centre drawn with probability ∝ squared distance to the nearest centre."""
    centres = [points[rng.integers(len(points))]]
    nearest = np.sum((points - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = nearest.sum()
        probabilities = nearest / total if total > 0 else None  # all duplicates: uniform
        centres.append(points[rng.choice(len(points), p=probabilities)])
        nearest = np.minimum(nearest, np.sum((points - centres[-1]) ** 2, axis=1))
    return np.array(centres)


def kmeans(
    points: np.ndarray, k: int, seed: int = 0, restarts: int = 10, max_iterations: int = 300,
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's K-means with k-means++ seeding, best of ``restarts`` by inertia.

    ``points`` ``[N, D]`` -> (labels ``[N]`` in 0..k-1, centroids ``[k, D]``). Deterministic
    for a given ``seed``; a cluster that empties keeps its previous centre.
    """
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for _ in range(restarts):
        centroids = _kmeans_plus_plus(points, k, rng)
        for _ in range(max_iterations):
            squared = np.sum((points[:, None, :] - centroids[None]) ** 2, axis=-1)
            labels = squared.argmin(axis=1)
            counts = np.bincount(labels, minlength=k)
            sums = np.zeros_like(centroids)
            np.add.at(sums, labels, points)
            updated = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centroids)
            if np.allclose(updated, centroids, rtol=0.0, atol=1e-12):
                break
            centroids = updated
        squared = np.sum((points[:, None, :] - centroids[None]) ** 2, axis=-1)
        labels = squared.argmin(axis=1)
        inertia = float(squared[np.arange(len(points)), labels].sum())
        if best is None or inertia < best[0]:
            best = (inertia, labels, centroids)
    return best[1], best[2]


DIVERSITY_CLUSTERS = 20   # HALO's cluster count for a test set's grasps


def diversity(keypoints: np.ndarray, n_clusters: int = DIVERSITY_CLUSTERS, seed: int = 0) -> tuple[float, float]:
    """HALO's cluster evaluation of a set of grasps: (entropy, mean cluster size in cm).

    ``keypoints`` ``[N, 21, 3]`` in metres (hand_asset.KEYPOINT_NAMES order: 16 joints in
    MANO order, then the thumb, index, middle, ring and pinky tips). Each grasp is put
    in the canonical frame of :func:`canonical_keypoints`, converted to cm and flattened
    to 63 values; K-means (seeded, k-means++) groups them into ``n_clusters`` clusters
    (N if there are fewer grasps). Entropy is the natural-log entropy of the cluster
    histogram, -Σ p_k ln p_k (0 when all grasps agree, at most ln 20 ≈ 3.0); cluster
    size is the mean Euclidean distance (63-d, cm) of each grasp to its centroid.
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if keypoints.ndim != 3 or keypoints.shape[1:] != (21, 3) or len(keypoints) == 0:
        raise ValueError(f"diversity expects keypoints [N, 21, 3], got {keypoints.shape}")
    return _cluster_diversity((canonical_keypoints(keypoints) * M_TO_CM).reshape(len(keypoints), -1), n_clusters, seed)


def pair_diversity(right: np.ndarray, left: np.ndarray, n_clusters: int = DIVERSITY_CLUSTERS,
                   seed: int = 0) -> tuple[float, float]:
    """:func:`diversity` over two-hand pairs: each pair's right and left keypoints
    ``[N, 21, 3]`` (metres, the left hand's as they are) put in the right hand's canonical
    frame, so that the left hand's pose and where it is from the right one both count; 126
    values a pair, in cm."""
    return _cluster_diversity(pair_features(right, left), n_clusters, seed)


def pair_features(right: np.ndarray, left: np.ndarray) -> np.ndarray:
    """``[N, 126]`` cm: each pair's right and left keypoints ``[N, 21, 3]`` (metres) in the right
    hand's canonical frame (:func:`canonical_keypoints`), flattened: how pairs are told apart."""
    right, left = np.asarray(right, dtype=np.float64), np.asarray(left, dtype=np.float64)
    if right.shape != left.shape or right.ndim != 3 or right.shape[1:] != (21, 3) or len(right) == 0:
        raise ValueError(f"pair diversity expects two keypoint sets [N, 21, 3], got {right.shape} and {left.shape}")
    origin, rotation = _canonical_frame(right)
    both = np.concatenate([right, left], axis=1) - origin[:, None]
    return (np.einsum("nij,nkj->nki", rotation, both) * M_TO_CM).reshape(len(right), -1)


def _cluster_diversity(features: np.ndarray, n_clusters: int, seed: int) -> tuple[float, float]:
    """(entropy, mean distance to the centroid) of K-means clusters of ``features [N, D]``."""
    k = min(n_clusters, len(features))
    labels, centroids = kmeans(features, k, seed=seed)
    shares = np.bincount(labels, minlength=k) / len(features)
    shares = shares[shares > 0]
    entropy = float(-(shares * np.log(shares)).sum())
    size = float(np.linalg.norm(features - centroids[labels], axis=1).mean())
    return entropy, size


def informative_diversity(keypoints: np.ndarray) -> tuple[float, float] | None:
    """:func:`diversity` where it says something about the grasps, else None: with no more
    than :data:`DIVERSITY_CLUSTERS` grasps each fills a cluster alone, and the entropy
    (ln N) and cluster size (0) describe how many there are, not how they differ."""
    return diversity(keypoints) if len(keypoints) > DIVERSITY_CLUSTERS else None


# -------------------------------------------------------------------------------- recovery


def epe_cm(pred_vertices: np.ndarray, gt_vertices: np.ndarray) -> float:
    """End-point error: mean Euclidean distance between corresponding vertices, in cm.

    ``pred_vertices`` and ``gt_vertices`` ``[..., V, 3]`` in metres, same shape.
    """
    pred, gt = np.asarray(pred_vertices, dtype=np.float64), np.asarray(gt_vertices, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"epe_cm: shapes differ, {pred.shape} vs {gt.shape}")
    return float(np.linalg.norm(pred - gt, axis=-1).mean() * M_TO_CM)


def auc(errors_cm: np.ndarray, max_cm: float = 5.0) -> float:
    """Area under the PCK curve of per-vertex errors over thresholds 0..``max_cm``, in [0, 1].

    PCK(t) is the share of errors ≤ t; the area is divided by ``max_cm``. Computed
    exactly, since ∫₀ᵀ 1[e ≤ t] dt = max(T - e, 0): AUC = mean(clip(1 - e / T, 0, 1)).
    (Evaluation scripts that sample 100 thresholds agree to within about 1 %.)
    ``errors_cm``: any shape, in cm.
    """
    errors = np.asarray(errors_cm, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        raise ValueError("auc needs at least one error")
    return float(np.clip(1.0 - errors / max_cm, 0.0, 1.0).mean())


def f_score(pred_points: np.ndarray, gt_points: np.ndarray, threshold_m: float) -> float:
    """F-score at ``threshold_m`` metres between two point sets ``[P, 3]`` and ``[G, 3]``.

    Precision: share of predicted points whose nearest ground-truth point is closer
    than the threshold; recall: share of ground-truth points whose nearest predicted
    point is closer than it; F = 2PR / (P + R), 0 when both are 0. In [0, 1].
    """
    pred, gt = np.asarray(pred_points, dtype=np.float64), np.asarray(gt_points, dtype=np.float64)
    precision = float(np.mean(cKDTree(gt).query(pred)[0] < threshold_m))
    recall = float(np.mean(cKDTree(pred).query(gt)[0] < threshold_m))
    if precision + recall == 0.0:
        return 0.0
    return 2.0 * precision * recall / (precision + recall)


def recovery_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Hand recovery figures for predicted vs ground-truth hand vertices.

    ``pred``, ``gt``: ``[V, 3]`` or a batch ``[B, V, 3]``, metres, corresponding vertices.
    Returns ``epe`` (cm, :func:`epe_cm`), ``auc`` (0-5 cm, over all vertices of all
    grasps), ``f5mm`` and ``f15mm`` (F-score at 5 and 15 mm on the vertex sets, mean
    over the batch).
    """
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[-1] != 3 or pred.ndim not in (2, 3):
        raise ValueError(f"recovery_metrics expects equal [V, 3] or [B, V, 3] arrays, got {pred.shape}, {gt.shape}")
    pred, gt = pred.reshape(-1, *pred.shape[-2:]), gt.reshape(-1, *gt.shape[-2:])
    errors = np.linalg.norm(pred - gt, axis=-1) * M_TO_CM
    return {
        "epe": float(errors.mean()),
        "auc": auc(errors),
        "f5mm": float(np.mean([f_score(p, g, 0.005) for p, g in zip(pred, gt)])),
        "f15mm": float(np.mean([f_score(p, g, 0.015) for p, g in zip(pred, gt)])),
    }


# ------------------------------------------------------------------------------- summary


def summarise(per_object: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Reduce per-object results and add an ``overall`` entry.

    ``per_object[name][metric]`` is either one number for the object (e.g. entropy,
    contact ratio) or a sequence of per-grasp numbers (e.g. displacement in cm,
    penetration in cm³). Per object, a sequence becomes its mean, plus
    ``<metric>_std``. In ``overall``: a per-grasp metric gets the mean and standard
    deviation (population, ddof 0) over all grasps of all objects pooled — for
    ``simulation_displacement`` this is the papers' "mean ± std"; a per-object number
    gets the mean over the objects that report it. Units are those of the inputs.
    """
    if "overall" in per_object:
        raise ValueError("'overall' is reserved for the summary; rename that object")
    summary: dict[str, dict[str, float]] = {}
    pooled: dict[str, list[float]] = {}
    per_object_numbers: dict[str, list[float]] = {}
    for name, metrics in per_object.items():
        reduced: dict[str, float] = {}
        for key, value in metrics.items():
            if np.ndim(value) == 0:
                reduced[key] = float(value)
                per_object_numbers.setdefault(key, []).append(float(value))
            else:
                values = np.asarray(value, dtype=np.float64).reshape(-1)
                reduced[key] = float(values.mean())
                reduced[f"{key}_std"] = float(values.std())
                pooled.setdefault(key, []).extend(values.tolist())
        summary[name] = reduced
    overall = {key: float(np.mean(values)) for key, values in per_object_numbers.items()}
    for key, values in pooled.items():
        overall[key] = float(np.mean(values))
        overall[f"{key}_std"] = float(np.std(values))
    summary["overall"] = overall
    return summary
