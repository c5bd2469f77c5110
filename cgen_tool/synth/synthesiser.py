"""Grasp synthesis: taxonomy templates closed onto objects, filtered like the literature's data.

The shipped model is trained on grasps made here, in the spirit of ObMan (a planner's
grasps on many objects). Per object:

1. **Hypotheses.** A batch of hands, each with a template (``presets/grasps/*.json``:
   an open and a closed pose, the parts expected to touch, the object sizes it suits)
   and a surface point whose thickness suits it. The hand is turned so that its
   approach direction (for power grasps the palm normal, ``-y`` in the canonical frame)
   points into the surface, rolled about the normal (wrap grasps put the palm's width
   along the direction in which the surface curves least, i.e. a cylinder's axis), and
   placed so that the template's grasp centre sits where the object's centre is along
   the normal.
2. **Approach and close** (GraspIt-style, batched, no gradients): the open hand backs
   off until it is clear of the object, moves in until it touches, then each finger
   closes along the template's open -> closed path (extrapolated a little) until it
   meets the surface; distal joints keep curling after the proximal one stops.
3. **Refine** by gradient descent in the anatomical angle space, many hands at once:
   each template 'touch' part's nearest non-dorsal vertex is pulled onto the surface,
   vertices inside the object are pushed out (``relu(-sdf)``), angles stay near the
   closed pose (weakly) and the wrist may move a little; angles are clamped into the
   joint limits after every step. A last pass pushes out residual penetration.
4. **Filter** with exact distances: penetration depth ≤ 3 mm (hand vertices in the
   object and object points in the hand), contact within 2 mm on ≥ 3 parts including
   the thumb (for templates that use it) and the palm (for power grasps), no part
   touching only with its back, no finger through another, the object held in
   pybullet (ObMan's protocol, displacement ≤ 2 cm), and no near-duplicate (mean
   keypoint distance < 1 cm) of a grasp already kept.

Everything is seeded: the same object, templates, config and seed give the same grasps.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from cgen_tool.measure import metrics, physics
from cgen_tool.objects.loading import sample_surface
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import unit
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.contact.closing import FingerCloser
from cgen_tool.core.hand_layout import NUM_JOINTS, PART_NAMES
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.sdf import PiecewiseHandSDF
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.objects.sdf import DEFAULT_MARGIN, ObjectSDF
from cgen_tool.core.paths import presets_dir
from cgen_tool.core.presets import read_json
from cgen_tool.hand.presets import pose_from_spec
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

APPROACHES = ("palm", "side", "top")
THUMB_PARTS = (13, 14, 15)
SCORE_NAMES = (
    "max_depth_mm", "contact_parts", "touch_coverage", "palm_distance_mm", "self_depth_mm",
    "sim_displacement_cm", "sim_displacement_1s_cm", "sim_pull_cm", "penetration_volume_cm3", "quality",
)


# ---------------------------------------------------------------------------- templates

@dataclass(frozen=True)
class GraspTemplate:
    """One grasp type of the taxonomy, read from ``presets/grasps/<name>.json``.

    Angles are the hand's anatomical pose space ``[15, 3]`` (flexion, abduction, twist in
    radians, as :meth:`HandModel.angles` returns them).
    """

    name: str
    description: str
    open_angles: torch.Tensor
    closed_angles: torch.Tensor
    touch: tuple[int, ...]            # part ids expected to touch the object
    uses_thumb: bool
    palm_contact: bool
    size_range: tuple[float, float]   # metres: object thickness the template suits
    approach: str                     # "palm", "side" or "top"


def template_names() -> list[str]:
    return sorted(p.stem for p in (presets_dir() / "grasps").glob("*.json"))


def read_template(name_or_path: str | os.PathLike, folder: str, what: str, known: Callable[[], list[str]],
                  keys: Sequence[str]) -> tuple[Path, dict, str]:
    """``(path, spec, where)`` of a template: a preset named in ``presets/<folder>/`` or a JSON
    file, holding ``keys``; ``where`` names it for error lines (``what`` and its name)."""
    path = Path(name_or_path)
    if path.suffix != ".json":
        path = presets_dir() / folder / f"{name_or_path}.json"
        if not path.exists():
            raise CgenError(f"unknown {what} '{name_or_path}' (known: {', '.join(known()) or 'none'})")
    spec = read_json(path, what)
    where = f"{what} '{path.stem}'"
    for key in keys:
        if key not in spec:
            raise CgenError(f"{where}: missing '{key}'")
    return path, spec, where


def object_size_m(spec: dict, where: str) -> tuple[float, float]:
    """A template's ``object_size_cm`` ``[min, max]``, checked, in metres."""
    size = spec["object_size_cm"]
    if (not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, (int, float)) for v in size)
            or not 0 < size[0] < size[1]):
        raise CgenError(f"{where}: 'object_size_cm' must be [min, max] with 0 < min < max")
    return float(size[0]) / 100.0, float(size[1]) / 100.0


def load_template(name_or_path: str | os.PathLike, hand: HandModel) -> GraspTemplate:
    """A template preset by name, or a template JSON file; :class:`CgenError` on bad content."""
    path, spec, where = read_template(name_or_path, "grasps", "grasp template", template_names,
                                      ("open", "closed", "touch", "object_size_cm"))
    angles = {}
    for key in ("open", "closed"):
        if not isinstance(spec[key], dict):
            raise CgenError(f"{where}: '{key}' must map joint names to [flexion, abduction, twist] degrees")
        pose = pose_from_spec({"joints": spec[key]}, hand, f"{where} ({key})")
        angles[key] = hand.limits.clamp(hand.angles(pose))[0].detach()
    touch = spec["touch"]
    if not isinstance(touch, list) or not touch or any(t not in PART_NAMES for t in touch):
        raise CgenError(f"{where}: 'touch' must list part names from {', '.join(PART_NAMES)}")
    uses_thumb = bool(spec.get("uses_thumb", any(t.startswith("thumb") for t in touch)))
    if uses_thumb and not any(t.startswith("thumb") for t in touch):
        raise CgenError(f"{where}: uses_thumb is true but no thumb part is in 'touch'")
    size_range = object_size_m(spec, where)
    approach = spec.get("approach", "palm")
    if approach not in APPROACHES:
        raise CgenError(f"{where}: 'approach' must be one of {', '.join(APPROACHES)}")
    return GraspTemplate(
        name=path.stem, description=str(spec.get("description", "")),
        open_angles=angles["open"], closed_angles=angles["closed"],
        touch=tuple(sorted({PART_NAMES.index(t) for t in touch})), uses_thumb=uses_thumb,
        palm_contact=bool(spec.get("palm_contact", "palm" in touch)),
        size_range=size_range, approach=approach,
    )


def load_templates(names: Sequence[str] | None = None, hand: HandModel | None = None) -> list[GraspTemplate]:
    """The named templates (all presets when None), in the order given."""
    hand = hand or HandModel.builtin("right")
    names = template_names() if names is None else list(names)
    if not names:
        raise CgenError("no grasp templates found under presets/grasps/")
    return [load_template(n, hand) for n in names]


# ------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class SynthesisConfig:
    """Knobs of the synthesiser. Lengths in metres unless the name says otherwise."""

    batch: int = 48                 # hypotheses optimised together
    max_rounds: int = 6             # batches per object at most
    give_up_after: int = 2          # ... and after this many, stop when fewer than
    give_up_rate: float = 0.03      # this share of the hypotheses so far were accepted
    time_limit: float = 900.0       # CPU s per object, then no new batch (CPU: load must not change the data)
    template_patience: int = 16     # hypotheses a template gets on an object without a success
    surface_samples: int = 4096     # candidate surface points
    sdf_resolution: int = 64        # grid points along the object's longest side, at least ...
    sdf_spacing: float = 0.003      # ... and as many as this spacing needs (thin walls), ...
    sdf_max_resolution: int = 96    # ... up to this many
    standoff: float = 0.004         # clearance kept by the approach before closing
    approach_extra_palm: float = 0.03   # how far past the planned place power grasps may move in
    approach_extra: float = 0.01
    wrap_diagonal_deg: tuple[float, float] = (15.0, 45.0)   # handle axis from the palm's width axis
    hook_diagonal_deg: tuple[float, float] = (-10.0, 10.0)  # ... for palm-free grasps (hook)
    antipodal_cos: float = 0.5      # gripped faces oppose within 60°
    sweep_steps: int = 24
    sweep_overshoot: float = 1.6    # the closing path runs to open + 1.6 (closed - open), clamped
    sweep_self_depth: float = 0.001 # a finger also stops this deep in the palm or another finger
    refine_steps: int = 70
    push_steps: int = 20
    lr_angles: float = 0.02
    lr_rotation: float = 0.01
    lr_translation: float = 0.002
    w_contact: float = 1.0          # per touch part, cm
    w_penetration: float = 2.0      # per penetrating vertex, cm
    w_prior: float = 0.05           # rad² from the template's closed pose
    w_rotation: float = 1.0         # rad² of wrist rotation
    w_translation: float = 0.05     # cm² of wrist translation
    w_self: float = 2.0             # finger-through-finger, cm per vertex
    squeeze: float = 0.001          # touch parts settle this deep: a grip presses (friction needs load)
    max_depth: float = 0.003        # filter: penetration depth
    contact_tolerance: float = 0.002
    palm_tolerance: float = 0.005
    min_parts: int = 3
    min_touch_coverage: float = 0.5
    max_self_depth: float = 0.003
    max_displacement_cm: float = 2.0
    sim_steps: int = 35
    sim_steps_long: int = 0         # also simulate this long (240 = 1 s, stricter) and score it; 0: off
    gravity: tuple[float, float, float] = physics.GRAVITY
    pull_test: bool = True          # also hold the object against a pull out of the hand
    dedup_cm: float = 1.0
    penetration_volume: bool = True  # score accepted grasps with the metric (about 0.15 s each)


@dataclass
class SynthesisStats:
    """What happened on one object: hypotheses and acceptances per template, rejections by reason."""

    tried: dict[str, int] = field(default_factory=dict)
    accepted: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, table: str, key: str, n: int = 1) -> None:
        d = getattr(self, table)
        d[key] = d.get(key, 0) + n

    def as_dict(self) -> dict:
        return {"tried": self.tried, "accepted": self.accepted, "rejected": self.rejected,
                "seconds": round(self.seconds, 2)}


SynthResult = tuple[Grasp, str, dict[str, float]]


# ---------------------------------------------------------------------------- geometry

def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b`` (``[3, 3]``)."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1.0 + 1e-9:  # opposite: turn half way round any perpendicular axis
        axis = unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = unit(np.asarray(axis, dtype=np.float64))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _pointing(angle: float, n: np.ndarray, align: np.ndarray, fingers: np.ndarray) -> float:
    """How well the fingers point along ``fingers`` after the hand is turned by ``angle`` about ``n``."""
    return float((_rotation_about(n, angle) @ align @ np.array([1.0, 0.0, 0.0])) @ fingers)


@dataclass
class Surface:
    """An object as the synthesiser places hands on it (metres, the object's frame)."""

    sdf: ObjectSDF
    points: np.ndarray          # [N, 3] surface samples
    normals: np.ndarray         # [N, 3] outward
    thickness: np.ndarray       # [N] through the object along -normal to an opposite face (inf: none)
    axes: np.ndarray            # [N, 3] least-curved surface direction
    clarity: np.ndarray         # [N] how clearly that direction stands out, 0..1
    object_points: torch.Tensor  # [<=2048, 3] for the filters
    refine_points: torch.Tensor  # [<=1024, 3] for the refinement

    def fits(self, t: GraspTemplate) -> np.ndarray:
        """``[N]`` bool: samples thick enough for ``t`` (and thin enough, for power grasps)."""
        lo, hi = t.size_range
        return (self.thickness >= 0.9 * lo) & ((self.thickness <= 1.05 * hi) | (t.approach != "palm"))


def surface_frames(points: np.ndarray, normals: np.ndarray, k: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Per surface point, the tangent direction in which the surface curves least and how
    clearly it does: ``([N, 3] unit, [N] in 0..1)``. From the spread of the normals of its
    ``k`` nearest neighbours: along a cylinder's axis normals do not change."""
    tree = cKDTree(points)
    _, idx = tree.query(points, k=min(k, len(points)))
    nb = normals[idx]                                                   # [N, k, 3]
    cov = np.einsum("nki,nkj->nij", nb, nb) / nb.shape[1]
    values, vectors = np.linalg.eigh(cov)                               # ascending
    axis = vectors[..., 0]
    axis = unit(axis - np.sum(axis * normals, -1, keepdims=True) * normals)
    clarity = (values[:, 1] - values[:, 0]) / np.maximum(values[:, 1], 1e-12)
    return axis, np.clip(clarity, 0.0, 1.0)


# --------------------------------------------------------------------------- physics

# ------------------------------------------------------------------------ synthesiser

class Synthesiser:
    """Reusable across objects: holds the hand, its part geometry and the templates."""

    def __init__(self, hand: HandModel | None = None, templates: Sequence[GraspTemplate] | None = None,
                 config: SynthesisConfig | None = None, hand_sdf: PiecewiseHandSDF | None = None):
        self.hand = hand or HandModel.builtin("right")
        if self.hand.side != "right":
            raise ValueError("the synthesiser makes right hands (left ones are their mirror images)")
        self.templates = list(templates) if templates is not None else load_templates(hand=self.hand)
        self.config = config or SynthesisConfig()
        self.shape = self.hand.default_shape()
        self.faces = self.hand.faces.numpy()
        self.hand_sdf = hand_sdf or cached_hand_sdf(self.hand, self.shape)
        asset = self.hand.asset
        labels = asset.part_labels
        self.labels = torch.as_tensor(labels)
        rest_v, rest_j = self.hand.rest(self.shape)
        self.rest_wrist = rest_j[0, 0].detach().numpy().astype(np.float64)
        normals = trimesh.Trimesh(rest_v[0].detach().numpy(), self.faces, process=False).vertex_normals
        # How much each vertex faces the palmar side of its part: rigid per part, so pose-invariant.
        palmar = asset.joint_frames[:, :, 2].copy()
        palmar[0] = [0.0, -1.0, 0.0]          # the palm's normal in the canonical frame
        facing = np.einsum("vc,vc->v", normals, palmar[labels])
        self.dorsal = torch.as_tensor(facing < -0.5)
        # Vertices a part may touch with: everything but its back.
        contact_ok = facing > -0.1
        groups = [np.where((labels == p) & contact_ok)[0] for p in range(NUM_JOINTS)]
        width = max(len(g) for g in groups)
        self.contact_index = torch.as_tensor(np.stack([np.pad(g, (0, width - len(g)), mode="edge") for g in groups]))
        pads = [np.where((labels == p) & (facing > 0.3))[0] for p in range(NUM_JOINTS)]
        self.pad_groups = [torch.as_tensor(g) for g in pads]
        self.palm_centre = np.asarray(rest_v[0].detach().numpy()[pads[0]].mean(0), dtype=np.float64)
        self.closer = FingerCloser.for_hand(self.hand, self.shape, self.hand_sdf, self.config.sweep_steps,
                                            self.config.sweep_self_depth)
        self._template_geometry = [self._geometry(t) for t in self.templates]
        self.trace: list | None = None   # set to a list to record the refinement's loss terms

    # -- set-up ------------------------------------------------------------------------
    def _geometry(self, t: GraspTemplate) -> dict:
        """Grasp centre, approach and opposition directions of a template, canonical hand frame."""
        with torch.no_grad():
            posed = self.closer.local(torch.stack([t.closed_angles, t.open_angles])).vertices.numpy().astype(np.float64)
        closed, opened = posed
        pads = {p: self.pad_groups[p].numpy() for p in t.touch}
        centre = np.concatenate([closed[pads[p]] for p in t.touch]).mean(0)
        if t.approach == "palm":
            approach = np.array([0.0, -1.0, 0.0])
        else:
            approach = unit(centre - self.palm_centre)
        thumb = [p for p in t.touch if p in THUMB_PARTS]
        rest = [p for p in t.touch if p not in THUMB_PARTS and p != 0]
        if thumb and rest:
            opposition = unit(np.concatenate([opened[pads[p]] for p in rest]).mean(0)
                               - np.concatenate([opened[pads[p]] for p in thumb]).mean(0))
        else:
            opposition = np.array([0.0, 0.0, 1.0])
        return {"centre": centre, "approach": approach, "opposition": opposition}

    # -- the public entry ----------------------------------------------------------------
    def synthesise(self, obj: ObjectMesh, n_grasps: int, seed: int = 0, stats: SynthesisStats | None = None,
                   log=None) -> list[SynthResult]:
        """Up to ``n_grasps`` accepted grasps on ``obj``: ``(Grasp, template name, scores)``."""
        cfg = self.config
        started, cpu_started = time.perf_counter(), time.process_time()
        stats = stats if stats is not None else SynthesisStats()
        rng = np.random.default_rng(seed)
        surface = self.surface(obj, rng)
        sdf, object_points, refine_points = surface.sdf, surface.object_points, surface.refine_points
        eligible = [i for i, t in enumerate(self.templates) if surface.fits(t).any()]
        kept: list[SynthResult] = []
        kept_keypoints: list[np.ndarray] = []
        per_template = {t.name: 0 for t in self.templates}
        misfits: dict[int, int] = {}
        tried_here: dict[int, int] = {}
        tried_before = sum(stats.tried.values())
        stability = physics.DropTest(sdf.vertices, sdf.faces)
        try:
            for round_ in range(cfg.max_rounds):
                if len(kept) >= n_grasps or not eligible:
                    break
                tried = sum(stats.tried.values()) - tried_before
                if round_ >= cfg.give_up_after and len(kept) < cfg.give_up_rate * tried:
                    break   # an object the templates do not suit: move on
                if time.process_time() - cpu_started > cfg.time_limit:
                    break
                hyp = self._hypotheses(eligible, per_template, surface, rng, misfits)
                if hyp is None:
                    break
                for ti, tname in zip(hyp["template_index"], hyp["template_names"]):
                    stats.count("tried", tname)
                    tried_here[ti] = tried_here.get(ti, 0) + 1
                angles, rot, trans = self.close(hyp, sdf, refine_points)
                candidates = self.screen(hyp, angles, rot, trans, sdf, object_points, stats)
                self._accept(candidates, n_grasps, kept, kept_keypoints, per_template, sdf, stability, stats)
                # A template that keeps failing on this object stops taking slots from the others.
                for ti in list(eligible):
                    if tried_here.get(ti, 0) >= cfg.template_patience and per_template[self.templates[ti].name] == 0:
                        eligible.remove(ti)
                if log:
                    log(f"{obj.name}: {len(kept)}/{n_grasps} after {sum(stats.tried.values())} hypotheses")
        finally:
            stability.close()
        stats.seconds += time.perf_counter() - started
        return kept

    def _accept(self, candidates: list[dict], n_grasps: int, kept: list, kept_keypoints: list, per_template: dict,
                sdf: ObjectSDF, stability: physics.DropTest, stats: SynthesisStats) -> None:
        """Take candidates that passed the geometric filters, template by template (the template
        with the fewest grasps so far first, its best candidate first), until ``n_grasps``:
        drop near-duplicates, simulate, score the penetration volume."""
        cfg = self.config
        queues: dict[str, list[dict]] = {}
        for c in sorted(candidates, key=lambda c: (-c["scores"]["touch_coverage"], c["scores"]["max_depth_mm"])):
            queues.setdefault(c["template"], []).append(c)
        order = list(queues)            # first-appearance order: deterministic
        while len(kept) < n_grasps and any(queues.values()):
            name = min((n for n in order if queues[n]), key=lambda n: per_template[n])
            c = queues[name].pop(0)
            scores = c["scores"]
            if kept_keypoints:
                gaps = np.linalg.norm(np.stack(kept_keypoints) - c["keypoints"], axis=-1).mean(-1)
                if float(gaps.min()) * 100.0 < cfg.dedup_cm:
                    stats.count("rejected", "duplicate")
                    continue
            horizons = (cfg.sim_steps, cfg.sim_steps_long) if cfg.sim_steps_long > cfg.sim_steps else (cfg.sim_steps,)
            d_short, *rest = stability.displacement(c["vertices"], self.faces, horizons, cfg.gravity,
                                                    stop_above=cfg.max_displacement_cm)
            d_long = rest[0] if rest else float("nan")
            scores["sim_displacement_cm"] = d_short
            scores["sim_displacement_1s_cm"] = d_long
            if not d_short <= cfg.max_displacement_cm:
                stats.count("rejected", "unstable")
                continue
            if cfg.pull_test:
                # The object pulled out of the hand, away from the palm: only a real grasp holds
                # it (an object merely resting on an upturned hand passes the gravity test).
                g = 9.8 * c["pull"]
                (d_pull,) = stability.displacement(c["vertices"], self.faces, (cfg.sim_steps,), tuple(g))
                scores["sim_pull_cm"] = d_pull
                if not d_pull <= cfg.max_displacement_cm:
                    stats.count("rejected", "unstable_pulled")
                    continue
            scores["penetration_volume_cm3"] = float("nan")
            if cfg.penetration_volume and sdf.watertight:
                try:
                    scores["penetration_volume_cm3"] = metrics.penetration_volume(
                        c["vertices"], self.faces, sdf.vertices, sdf.faces)
                except ValueError:
                    pass
            scores["quality"] = float(scores["max_depth_mm"] + d_short)
            grasp = Grasp(side="right", pose=c["pose"], shape=self.shape[0].numpy().astype(np.float64),
                          trans=c["trans"], hand=self.hand.asset.name, scores=dict(scores))
            kept.append((grasp, name, scores))
            kept_keypoints.append(c["keypoints"])
            per_template[name] += 1
            stats.count("accepted", name)

    # -- 1. hypotheses -------------------------------------------------------------------
    def surface(self, obj: ObjectMesh, rng: np.random.Generator) -> "Surface":
        """The object as the synthesiser sees it: its SDF and seeded surface samples."""
        cfg = self.config
        span = float(np.ptp(np.asarray(obj.vertices), axis=0).max()) + 2 * DEFAULT_MARGIN
        resolution = int(min(cfg.sdf_max_resolution, max(cfg.sdf_resolution, math.ceil(span / cfg.sdf_spacing) + 1)))
        sdf = ObjectSDF(obj.vertices, obj.faces, resolution=resolution)
        points, normals = sample_surface(ObjectMesh(obj.name, sdf.vertices, sdf.faces), cfg.surface_samples,
                                         seed=int(rng.integers(2**31)))
        thickness, exit_normals = sdf.cast(points - 1e-4 * normals, -normals)
        # Power grasps squeeze between opposite faces: where the ray through the object leaves
        # through a face turned well away from the entry (not a rim, edge or corner).
        opposite = np.einsum("nc,nc->n", exit_normals, normals) < -cfg.antipodal_cos
        thickness = np.where(np.isfinite(thickness) & opposite, thickness, np.inf)
        axes, clarity = surface_frames(points, normals)
        object_points = torch.as_tensor(points[:: max(1, len(points) // 2048)], dtype=self.hand.dtype)
        return Surface(sdf, points, normals, thickness, axes, clarity, object_points,
                       object_points[:: max(1, len(object_points) // 1024)])

    def _hypotheses(self, eligible: list[int], per_template: dict, surface: "Surface", rng,
                    misfits: dict) -> dict | None:
        """A batch of placed hypotheses; templates that keep failing to fit leave ``eligible``."""
        cfg = self.config
        placed = []
        while len(placed) < cfg.batch and eligible:
            # Templates with the fewest grasps so far come first; ties broken at random.
            counts = np.array([per_template[self.templates[i].name] for i in eligible], dtype=np.float64)
            weights = np.exp(-(counts - counts.min()) / 2.0)
            ti = int(rng.choice(eligible, p=weights / weights.sum()))
            where = self.place(ti, surface, rng)
            if where is None:
                misfits[ti] = misfits.get(ti, 0) + 1
                if misfits[ti] >= 3:
                    eligible.remove(ti)
                continue
            placed.append((ti, *where))
        return self.batch(placed) if placed else None

    def batch(self, placed: list[tuple[int, np.ndarray, np.ndarray]]) -> dict:
        """The hypotheses ``(template index, orientation [3, 3], grasp centre [3])`` as one batch."""
        cfg = self.config
        rots, centres, touch, approach, extra = [], [], [], [], []
        for ti, r0, q in placed:
            t, geo = self.templates[ti], self._template_geometry[ti]
            rots.append(r0)
            centres.append(q - r0 @ geo["centre"])       # wrist translation putting the centre at q
            mask = torch.zeros(NUM_JOINTS)
            mask[list(t.touch)] = 1.0
            touch.append(mask)
            approach.append(r0 @ geo["approach"])        # = -n, into the object
            extra.append(cfg.approach_extra_palm if t.palm_contact else cfg.approach_extra)
        chosen = [ti for ti, _, _ in placed]
        templates = [self.templates[ti] for ti in chosen]
        dt = self.hand.dtype
        return {
            "rot": torch.as_tensor(np.stack(rots), dtype=dt),
            "trans": torch.as_tensor(np.stack(centres), dtype=dt),
            "open": torch.stack([t.open_angles for t in templates]),
            "closed": torch.stack([t.closed_angles for t in templates]), "touch": torch.stack(touch),
            "template_names": [t.name for t in templates], "template_index": chosen,
            "palm": torch.as_tensor([t.palm_contact for t in templates]),
            "thumb": torch.as_tensor([t.uses_thumb for t in templates]),
            "approach": torch.as_tensor(np.stack(approach), dtype=dt),
            "extra": torch.as_tensor(extra, dtype=dt),
        }

    def place(self, ti: int, surface: "Surface", rng, allowed: np.ndarray | None = None,
              fingers: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Orientation ``[3, 3]`` and object centre ``[3]`` for template ``ti``, or None if it does not fit.

        Power grasps suit the object's thickness along the approach; precision grasps its
        width between thumb and fingers, checked once the hand is oriented. ``allowed``
        (``[N]`` bool over the surface samples) keeps the hand to a region; ``fingers``
        (a unit direction) turns it about the normal so that its fingers point that way
        as nearly as the grasp allows (two hands that come from one body).
        """
        cfg = self.config
        t = self.templates[ti]
        geo = self._template_geometry[ti]
        lo, hi = t.size_range
        power = t.approach == "palm"
        fits = surface.fits(t) if allowed is None else surface.fits(t) & allowed
        fits = np.where(fits)[0]
        if len(fits) == 0:
            return None
        points, normals, thickness = surface.points, surface.normals, surface.thickness
        for _attempt in range(8):
            i = int(rng.choice(fits))
            p, n = points[i], normals[i]
            align = _align(geo["approach"], -n)
            if power and surface.clarity[i] > 0.5 and rng.random() < 0.85:
                # A handle lies diagonally across the palm, from the index knuckle to the heel
                # of the hand: put that hand direction along the least-curved surface direction.
                # (a hook takes the handle square across the fingers)
                phi = rng.uniform(*(cfg.wrap_diagonal_deg if t.palm_contact else cfg.hook_diagonal_deg)) * math.pi / 180.0
                along = align @ np.array([-math.sin(phi), 0.0, math.cos(phi)])
                cur = unit(along - np.dot(along, n) * n)
                sign = 1 if rng.random() < 0.5 else -1
                noise = rng.normal(0, 0.1)
                turns = [math.atan2(np.dot(np.cross(cur, s * surface.axes[i]), n), np.dot(cur, s * surface.axes[i]))
                         + noise for s in (sign, -sign)]
                angle = turns[0] if fingers is None else max(turns, key=lambda a: _pointing(a, n, align, fingers))
            elif fingers is None:
                angle = rng.uniform(-math.pi, math.pi)
            else:
                finger = align @ np.array([1.0, 0.0, 0.0])
                angle = (math.atan2(np.dot(np.cross(finger, fingers), n), np.dot(finger, fingers) - np.dot(finger, n)
                                    * np.dot(fingers, n)) + rng.normal(0, 0.3))
            r0 = _rotation_about(n, angle) @ align
            # (a large object: the grasp centre sits where the template's centre is, not mid-object)
            q = p - n * min(0.5 * thickness[i], 0.5 * hi, 0.06)
            if power:
                return r0, q
            # Precision grasps: the width between thumb and fingers, on faces that oppose.
            o = r0 @ geo["opposition"]
            t_hit, n_hit = surface.sdf.cast(np.stack([q, q]), np.stack([o, -o]))
            width = float(t_hit.sum())
            facing = float(n_hit[0] @ o) > cfg.antipodal_cos and float(-n_hit[1] @ o) > cfg.antipodal_cos
            if 0.8 * lo <= width <= 1.2 * hi and facing:
                return r0, q
        return None

    # -- 2./3. approach, close, refine ------------------------------------------------------
    def _world(self, local: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """``[B, P, 3]`` canonical points -> world, ``x -> R x + t``."""
        return local @ rot.transpose(1, 2) + trans[:, None]

    def close(self, hyp: dict, sdf: ObjectSDF, object_points: torch.Tensor):
        """Approach, close and refine a batch of hypotheses: finger angles ``[B, 15, 3]``, rotations, translations."""
        cfg = self.config
        rot, trans = hyp["rot"], hyp["trans"].clone()
        approach = hyp["approach"]                           # [B, 3] into the object
        b = rot.shape[0]
        with torch.no_grad():
            open_local = self.closer.local(hyp["open"]).vertices     # [B, V, 3]
            # Come in along the approach line from 12 cm out; stop before the first contact,
            # at the latest `extra` past the planned place.
            base = self._world(open_local, rot, trans)
            offsets = torch.arange(-0.12, float(hyp["extra"].max()) + 1e-9, 0.0025, dtype=rot.dtype)
            reach = torch.full((b,), float("nan"), dtype=rot.dtype)
            moving = torch.ones(b, dtype=torch.bool)
            for s in offsets:
                within = s <= hyp["extra"] + 1e-9
                clear = sdf(base + s * approach[:, None]).amin(1) > cfg.standoff
                advance = moving & within & clear
                reach = torch.where(advance, s, reach)
                moving = advance
                if not moving.any():
                    break
            reach = torch.nan_to_num(reach, nan=-0.12)
            trans = trans + reach[:, None] * approach

            # Close every finger along its path until it meets the surface. Power grasps close
            # joint by joint from the knuckle out (the finger wraps, GraspIt-style); precision
            # grasps move all joints of a finger together, as the template's path says.
            target = self.hand.limits.clamp(hyp["open"] + cfg.sweep_overshoot * (hyp["closed"] - hyp["open"]))
            angles = hyp["open"].clone()
            power = hyp["palm"]
            for level in range(3):
                rows = torch.zeros(b, 15, dtype=torch.bool)
                rows[power, level::3] = True                   # this joint of every finger
                if level == 0:
                    rows[~power] = True                        # precision: the whole finger at once
                moved = self.closer.sweep(angles, target, rows, rot, trans, sdf)
                angles = torch.where(rows[..., None], moved, angles)
        return self._refine(angles, hyp, rot, trans, sdf, object_points)

    def _refine(self, angles: torch.Tensor, hyp: dict, rot0: torch.Tensor, trans0: torch.Tensor, sdf: ObjectSDF,
                object_points: torch.Tensor):
        cfg = self.config
        b = angles.shape[0]
        limits = self.hand.limits
        angles = angles.clone().requires_grad_(True)
        delta_r = torch.zeros(b, 3, dtype=angles.dtype, requires_grad=True)
        delta_t = torch.zeros(b, 3, dtype=angles.dtype, requires_grad=True)
        touch = hyp["touch"]
        closed = hyp["closed"]
        with torch.no_grad():
            pivot = self._world(torch.as_tensor(self.palm_centre, dtype=angles.dtype).expand(b, 1, 3), rot0, trans0)[:, 0]
        n_points = len(object_points)
        hand_cutoff = torch.cat([torch.zeros(n_points, NUM_JOINTS, dtype=angles.dtype), self.closer.cutoff])

        def transform():
            r = axis_angle_to_matrix(delta_r) @ rot0
            t = ((trans0 - pivot)[:, None] @ axis_angle_to_matrix(delta_r).transpose(1, 2))[:, 0] + pivot + delta_t
            return r, t

        def terms(w_contact: float, w_pen: float, slack: float):
            r, t = transform()
            posed = self.closer.local(angles)
            world = self._world(posed.vertices, r, t)
            s = sdf(world)                                                    # [B, V]
            near = s[:, self.contact_index].amin(-1)                          # [B, 16] nearest usable vertex per part
            contact = (touch * (near + cfg.squeeze).abs()).sum(1) * 100.0
            penetration = torch.relu(-s - slack).sum(1) * 100.0
            # One hand-SDF lookup for the object points inside the hand (edges and corners poke
            # in between hand vertices) and the finger vertices inside other parts.
            queries = torch.cat([(object_points[None] - t[:, None]) @ r, posed.vertices[:, self.closer.watched]], 1)
            d = self.hand_sdf.part_distances(queries, posed, cutoff=hand_cutoff)
            inside, self_d = d[:, :n_points], d[:, n_points:].masked_fill(self.closer.allowed, 1.0)
            penetration = penetration + torch.relu(-inside.amin(-1) - slack).sum(1) * 100.0
            prior = ((angles - closed) ** 2).sum((1, 2))
            wrist = cfg.w_rotation * (delta_r ** 2).sum(1) + cfg.w_translation * ((delta_t * 100.0) ** 2).sum(1)
            self_pen = torch.relu(-self_d).sum((1, 2)) * 100.0
            if self.trace is not None:
                self.trace.append({"contact": contact.detach(), "penetration": penetration.detach(),
                                   "prior": prior.detach(), "self": self_pen.detach(), "min_sdf": s.detach().amin(1)})
            return (w_contact * contact + w_pen * penetration + cfg.w_prior * prior + wrist
                    + cfg.w_self * self_pen)

        opt = torch.optim.Adam([
            {"params": [angles], "lr": cfg.lr_angles},
            {"params": [delta_r], "lr": cfg.lr_rotation},
            {"params": [delta_t], "lr": cfg.lr_translation},
        ])
        # Contact and penetration balance at the surface with up to half a millimetre of give;
        # the last pass pushes out whatever is deeper than the filters' tolerance allows.
        # Steps shrink along a cosine to a tenth; the last pass, at a tenth of the step,
        # weighs penetration up to press out what is deeper than the squeeze.
        schedule = [(cfg.w_contact, cfg.w_penetration, cfg.squeeze + 0.0005,
                     0.1 + 0.45 * (1 + math.cos(math.pi * k / max(1, cfg.refine_steps))))
                    for k in range(cfg.refine_steps)]
        schedule += [(cfg.w_contact, 3.0 * cfg.w_penetration, cfg.squeeze + 0.0005, 0.1)] * cfg.push_steps
        base_lr = [group["lr"] for group in opt.param_groups]
        for wc, wp, slack, scale in schedule:
            for group, lr in zip(opt.param_groups, base_lr):
                group["lr"] = lr * scale
            opt.zero_grad()
            loss = terms(wc, wp, slack).sum()
            loss.backward()
            opt.step()
            with torch.no_grad():
                angles.copy_(limits.clamp(angles))
        with torch.no_grad():
            r, t = transform()
        return angles.detach(), r.detach(), t.detach()

    # -- 4. filters ------------------------------------------------------------------------
    def screen(self, hyp, angles, rot, trans, sdf: ObjectSDF, object_points, stats: SynthesisStats) -> list[dict]:
        """The geometric filters (exact distances): candidates that pass, with their scores and
        their hypothesis' ``index`` in the batch."""
        cfg = self.config
        b = angles.shape[0]
        dt = self.hand.dtype
        with torch.no_grad():
            posed_local = self.closer.local(angles)
            world = self._world(posed_local.vertices, rot, trans).numpy().astype(np.float64)
            keypoints = self._world(posed_local.keypoints, rot, trans).numpy().astype(np.float64)
            glob = matrix_to_axis_angle(rot)
            pose = self.hand.pose_from_angles(glob, angles)
            # skin() turns about the wrist joint: x' = R (x - J0) + J0 + trans
            j0 = torch.as_tensor(self.rest_wrist, dtype=dt)
            mano_trans = trans + (rot @ j0) - j0
            posed = self.hand.skin(pose, self.shape.expand(b, -1), mano_trans)
            inner = self.hand_sdf(object_points.expand(b, -1, -1), posed)               # [B, N] object pts in hand
            self_depth = -torch.clamp(self._self_depths(posed), max=0.0)               # [B]
        labels = self.labels.numpy()
        dorsal = self.dorsal.numpy()
        candidates = []
        hyp["reasons"] = [None] * b
        for i in range(b):
            name = hyp["template_names"][i]
            t = self.templates[hyp["template_index"][i]]
            s = sdf.exact(world[i])                                               # [V]
            depth = max(0.0, -float(s.min()), -float(inner[i].min()))
            part_min = np.array([s[labels == p].min() for p in range(NUM_JOINTS)])
            in_contact = part_min <= cfg.contact_tolerance
            contact_parts = int(in_contact.sum())
            touch = list(t.touch)
            coverage = float(in_contact[touch].mean())
            palm_distance = float(part_min[0])
            scores = {
                "max_depth_mm": depth * 1000.0, "contact_parts": float(contact_parts),
                "touch_coverage": coverage, "palm_distance_mm": palm_distance * 1000.0,
                "self_depth_mm": float(self_depth[i]) * 1000.0,
            }
            reason = None
            if depth > cfg.max_depth:
                reason = "penetration"
            elif contact_parts < cfg.min_parts:
                reason = "too_few_contacts"
            elif t.uses_thumb and not in_contact[list(THUMB_PARTS)].any():
                reason = "no_thumb_contact"
            elif t.palm_contact and palm_distance > cfg.palm_tolerance:
                reason = "palm_not_touching"
            elif coverage < cfg.min_touch_coverage:
                reason = "template_parts_missing"
            elif float(self_depth[i]) > cfg.max_self_depth:
                reason = "finger_through_finger"
            else:
                for p in range(1, NUM_JOINTS):
                    if not in_contact[p]:
                        continue
                    front = s[(labels == p) & ~dorsal].min(initial=np.inf)
                    back = s[(labels == p) & dorsal].min(initial=np.inf)
                    if back <= 0.001 and front > cfg.contact_tolerance:
                        reason = "back_of_finger"
                        break
            if reason is not None:
                stats.count("rejected", reason)
                hyp["reasons"][i] = reason
                continue
            pull = rot[i].numpy().astype(np.float64) @ self._template_geometry[hyp["template_index"][i]]["approach"]
            candidates.append({
                "index": i, "template": name, "scores": scores, "vertices": world[i], "keypoints": keypoints[i],
                "pull": pull,
                "pose": pose[i].numpy().astype(np.float64), "trans": mano_trans[i].numpy().astype(np.float64),
            })
        return candidates

    def _self_depths(self, posed) -> torch.Tensor:
        """``[B]`` deepest (most negative) signed distance of a finger vertex inside a non-adjacent part."""
        return self.closer.self_depths(posed).amin(1)
