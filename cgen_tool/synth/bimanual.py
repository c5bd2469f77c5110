"""Two hands on one object: pair templates placed and closed together, filtered as a pair.

A pair template (``presets/grasps_two/*.json``) names a grasp template for each hand and a
*layout*, where on the object the two hands go for one body to hold it:

- ``sides``: palms on the object's left and right sides (a box or a ball carried in front);
- ``ends``: near the two ends of its longest axis (a bar, a pole, a board);
- ``cap``: one hand on the body, the other on the top (a bottle and its cap);
- ``under``: both palms under it, one each side (a tray, a basin).

Each pair gets a body frame: a horizontal facing direction ``f`` (from the body to the
object), up ``+y`` and the body's right ``r = f x up``. The layout turns that into a region of
the surface for each hand and a direction for its fingers (mostly ``f``: arms reach forward),
so that the right hand is on the right and neither arm crosses the other. Each hand is then
placed, approached, closed and refined by :class:`~cgen_tool.synth.synthesiser.Synthesiser`
exactly as a one-hand grasp (the left hand on the mirrored object, mirrored back), and must
pass the one-hand geometric filters. The pair must then also pass:

- no hand-hand interpenetration deeper than 2 mm (the two closed meshes, both ways);
- the right hand's wrist on the body's right of the left one's;
- the drop test with both hands static (pybullet, gravity along -y), run on the hands as
  closed and as stored (float32 parameters, skinned again): a hold that so small a change
  breaks (a box squeezed between two palms can be that finely balanced) is not kept;
- no near-duplicate of a pair already kept.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MIRROR, mirror_pose
from cgen_tool.core.paths import presets_dir
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.measure import metrics, physics
from cgen_tool.synth.synthesiser import (Surface, SynthesisStats, Synthesiser, load_template, object_size_m,
                                         read_template)

LAYOUTS = ("sides", "ends", "cap", "under")
UP = np.array([0.0, 1.0, 0.0])
SIDES_MIN_WIDTH_M = 0.12   # palms pressed on two sides of something narrower rub a stick, they do not carry it
PAIR_SCORE_NAMES = ("hand_hand_depth_mm", "sim_displacement_cm", "right_depth_mm", "left_depth_mm")


@dataclass(frozen=True)
class PairTemplate:
    """Two one-hand templates and where they go, read from ``presets/grasps_two/<name>.json``."""

    name: str
    description: str
    right: str                        # one-hand template of each hand: a name in presets/grasps/
    left: str                         # or presets/grasps_two/hands/
    layout: str
    size_range: tuple[float, float]   # metres: the object's largest side


@dataclass(frozen=True)
class PairConfig:
    """Knobs of the pair synthesiser; each hand's own are the one-hand ``SynthesisConfig``, whose
    ``batch`` of hands makes half as many pairs placed and closed together."""

    max_rounds: int = 6
    give_up_after: int = 3            # rounds, then stop when fewer than
    give_up_rate: float = 0.02        # this share of the pairs so far were accepted
    max_hand_depth_mm: float = 2.0    # hand-hand interpenetration
    max_displacement_cm: float = 2.0  # drop test, both hands static
    sim_steps: int = 35
    dedup_cm: float = 1.0             # mean keypoint distance over both hands
    finger_tilt_deg: float = 50.0     # fingers point forward, tilted up by up to this
    misfit_limit: int = 8             # placements a pair template may miss on an object before it is dropped
    min_region_share: float = 0.02    # of the surface samples, in each hand's region


PairResult = tuple[Grasp, Grasp, str, dict[str, float]]


def pair_template_names() -> list[str]:
    return sorted(p.stem for p in (presets_dir() / "grasps_two").glob("*.json"))


def _hand_template_path(name: str) -> str:
    own = presets_dir() / "grasps_two" / "hands" / f"{name}.json"
    return str(own) if own.exists() else name


def load_pair_template(name_or_path: str | os.PathLike) -> PairTemplate:
    """A pair template preset by name, or a JSON file; :class:`CgenError` on bad content."""
    path, spec, where = read_template(name_or_path, "grasps_two", "pair template", pair_template_names,
                                      ("right", "left", "layout", "object_size_cm"))
    if spec["layout"] not in LAYOUTS:
        raise CgenError(f"{where}: 'layout' must be one of {', '.join(LAYOUTS)}")
    return PairTemplate(name=path.stem, description=str(spec.get("description", "")), right=str(spec["right"]),
                        left=str(spec["left"]), layout=spec["layout"], size_range=object_size_m(spec, where))


def load_pair_templates(names: Sequence[str] | None = None) -> list[PairTemplate]:
    names = pair_template_names() if names is None else list(names)
    if not names:
        raise CgenError("no pair templates found under presets/grasps_two/")
    return [load_pair_template(n) for n in names]


def mirrored_object(obj: ObjectMesh) -> ObjectMesh:
    """The object reflected through z (faces turned to stay outward): where left hands are made."""
    faces = np.asarray(obj.faces)[:, ::-1].copy()
    return ObjectMesh(f"{obj.name}_mirrored", np.asarray(obj.vertices) @ MIRROR, faces, source=obj.source)


def _horizontal(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0, 2 * math.pi)
    return np.array([math.cos(a), 0.0, math.sin(a)])


@dataclass(frozen=True)
class PairLayout:
    """Where the two hands of one pair go: a body frame (facing ``f``, horizontal, from the
    body to the object; its right ``r = f x up``), each hand's finger direction, and what
    :meth:`masks` needs to mark each hand's region on any surface samples of the object."""

    kind: str
    facing: np.ndarray
    right: np.ndarray
    right_fingers: np.ndarray
    left_fingers: np.ndarray
    centre: np.ndarray                # the object's bounding-box centre
    half_up: float                    # its half height
    half_right: float                 # its half width along r
    axis: np.ndarray | None = None    # ends: the long axis, pointing to the right hand's end
    half_axis: float = 1.0
    vertical: bool = False

    @classmethod
    def draw(cls, kind: str, points: np.ndarray, rng: np.random.Generator, tilt_deg: float = 50.0) -> "PairLayout":
        """A layout of ``kind`` on an object sampled by ``points [N, 3]`` (y up)."""
        if kind not in LAYOUTS:
            raise CgenError(f"unknown pair layout {kind!r}; use one of {', '.join(LAYOUTS)}")
        centre = 0.5 * (points.min(0) + points.max(0))
        rel = points - centre
        half_up = max(float(np.abs(rel @ UP).max()), 1e-9)
        axis, vertical, facing = None, False, _horizontal(rng)
        if kind == "ends":
            # the longest axis; a horizontal one is faced square on, the right hand at its right end
            axis = np.linalg.svd(rel - rel.mean(0), full_matrices=False)[2][0]
            vertical = abs(float(axis @ UP)) > 0.7
            if vertical:
                axis = axis * (1 if rng.random() < 0.5 else -1)      # which hand is higher
            else:
                flat = axis - (axis @ UP) * UP
                facing = np.cross(UP, flat / np.linalg.norm(flat)) * (1 if rng.random() < 0.5 else -1)
                axis = axis if axis @ np.cross(facing, UP) > 0 else -axis
        right = np.cross(facing, UP)
        fingers = [facing, facing]
        if kind == "sides":          # fingers forward, tilted up a little
            tilts = [math.radians(rng.uniform(0.0, tilt_deg)) for _ in range(2)]
            fingers = [math.cos(t) * facing + math.sin(t) * UP for t in tilts]
        elif kind == "under":        # forward and a little inward
            fingers = [facing - 0.3 * right, facing + 0.3 * right]
            fingers = [f / np.linalg.norm(f) for f in fingers]
        half_axis = 1.0 if axis is None else max(float(np.abs(rel @ axis).max()), 1e-9)
        return cls(kind, facing, right, fingers[0], fingers[1], centre, half_up,
                   max(float(np.abs(rel @ right).max()), 1e-9), axis, half_axis, vertical)

    @staticmethod
    def suits(kind: str, points: np.ndarray) -> bool:
        """Whether the object sampled by ``points`` has what a layout of ``kind`` needs: a cap
        layout a top (above three quarters of the height) at most 60 % as wide as the object."""
        if kind != "cap":
            return True
        rel = points - 0.5 * (points.min(0) + points.max(0))
        h = rel @ UP / max(float(np.abs(rel @ UP).max()), 1e-9)
        width = np.linalg.norm(rel - np.outer(rel @ UP, UP), axis=1)
        return bool((h > 0.75).any() and width[h > 0.75].max() <= 0.6 * width.max())

    def masks(self, points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(right [N], left [N])``: the samples (object frame) each hand may be placed on."""
        rel = points - self.centre
        h = rel @ UP / self.half_up
        n_up, n_right = normals @ UP, normals @ self.right
        if self.kind == "ends":
            along = rel @ self.axis / self.half_axis
            if self.vertical:
                side_r, side_l = n_right > 0.3, n_right < -0.3
            else:
                side_r = side_l = n_up > 0.3                       # overhand, palms on top
            return side_r & (along > 0.3) & (along < 0.95), side_l & (along < -0.3) & (along > -0.95)
        if self.kind == "sides":
            middle = (np.abs(h) < 0.7) & (2 * self.half_right >= SIDES_MIN_WIDTH_M)
            return (n_right > 0.7) & middle, (n_right < -0.7) & middle
        if self.kind == "cap":
            body = (np.abs(n_up) < 0.4) & (h > -0.7) & (h < 0.3) & (n_right > 0.3)
            return body, h > 0.75
        across = rel @ self.right / self.half_right                    # under
        below = n_up < -0.6
        return below & (across > 0.35), below & (across < -0.35)


def hand_templates(pairs: Sequence[PairTemplate], hand) -> list:
    """The one-hand templates ``pairs`` name (from presets/grasps_two/hands/ or presets/grasps/), once each."""
    names = sorted({n for t in pairs for n in (t.right, t.left)})
    return [load_template(_hand_template_path(n), hand) for n in names]


class PairSynthesiser:
    """Reusable across objects: a right-hand :class:`Synthesiser` holding every hand template
    the pair templates name, and the pair templates."""

    def __init__(self, templates: Sequence[PairTemplate] | None = None, config: PairConfig | None = None,
                 synth: Synthesiser | None = None):
        from cgen_tool.hand.model import HandModel

        self.templates = list(templates) if templates is not None else load_pair_templates()
        self.config = config or PairConfig()
        if synth is None:
            hand = HandModel.builtin("right")
            synth = Synthesiser(hand, hand_templates(self.templates, hand))
        self.synth = synth
        self.hand = synth.hand               # the right hand, as a one-hand synthesiser's
        self._index = {t.name: i for i, t in enumerate(synth.templates)}
        for t in self.templates:
            for name in (t.right, t.left):
                if name not in self._index:
                    raise CgenError(f"pair template '{t.name}': the synthesiser has no hand template '{name}'")
        self.hands = {"right": synth.hand, "left": synth.hand.mirrored()}
        self.left_faces = self.hands["left"].faces.numpy()

    def _stored_grasps(self, right: dict, left: dict) -> tuple[Grasp, Grasp]:
        """The two hands of a pair of candidates as a dataset stores them (float32 values)."""
        def stored(values: np.ndarray) -> np.ndarray:
            return np.asarray(values, np.float32).astype(np.float64)

        shape = stored(self.synth.shape[0].numpy())
        hand = self.synth.hand.asset.name
        return (Grasp(side="right", pose=stored(right["pose"]), shape=shape, trans=stored(right["trans"]), hand=hand),
                Grasp(side="left", pose=stored(mirror_pose(left["pose"])), shape=shape,
                      trans=stored(left["trans"] @ MIRROR), hand=hand))

    def synthesise(self, obj: ObjectMesh, n_pairs: int, seed: int = 0, stats: SynthesisStats | None = None,
                   log=None) -> list[PairResult]:
        """Up to ``n_pairs`` accepted pairs on ``obj``: ``(right Grasp, left Grasp, pair template, scores)``."""
        import time

        cfg = self.config
        started = time.perf_counter()
        stats = stats if stats is not None else SynthesisStats()
        rng = np.random.default_rng(seed)
        right_surface = self.synth.surface(obj, rng)
        left_surface = self.synth.surface(mirrored_object(obj), rng)
        size = float(np.ptp(right_surface.points, axis=0).max())
        eligible = [t for t in self.templates if t.size_range[0] <= size <= t.size_range[1]
                    and PairLayout.suits(t.layout, right_surface.points)]
        kept: list[PairResult] = []
        kept_keypoints: list[np.ndarray] = []
        per_template = {t.name: 0 for t in self.templates}
        misfits: dict[str, int] = {}
        fitted: set[str] = set()
        stability = physics.DropTest(right_surface.sdf.vertices, right_surface.sdf.faces)
        tried = 0
        try:
            for round_ in range(cfg.max_rounds):
                if len(kept) >= n_pairs or not eligible:
                    break
                if round_ >= cfg.give_up_after and len(kept) < cfg.give_up_rate * tried:
                    break
                placed = self._place_pairs(eligible, per_template, right_surface, left_surface, rng, stats, misfits,
                                           fitted)
                if not placed:
                    break
                tried += len(placed)
                for _, _, _, name in placed:
                    stats.count("tried", name)
                right = self._close_side([(ti, r, q) for (ti, r, q), _, _, _ in placed], right_surface, stats, "right")
                left = self._close_side([(ti, r, q) for _, (ti, r, q), _, _ in placed], left_surface, stats, "left")
                pairs = [(k, right[k], left[k]) for k in range(len(placed)) if k in right and k in left]
                self._accept(pairs, placed, n_pairs, kept, kept_keypoints, per_template, stability, stats)
                if log:
                    log(f"{obj.name}: {len(kept)}/{n_pairs} pairs after {tried} tried")
        finally:
            stability.close()
        stats.seconds += time.perf_counter() - started
        return kept

    # -- placing and closing ---------------------------------------------------------------
    def _place_pairs(self, eligible: list[PairTemplate], per_template: dict, right_surface: Surface,
                     left_surface: Surface, rng: np.random.Generator, stats: SynthesisStats,
                     misfits: dict[str, int], fitted: set[str]) -> list:
        """A batch of ``((ti, rot, centre) right, (ti, rot, centre) left (mirrored frame), PairLayout, template)``;
        a pair template that keeps failing to fit the object (``misfits``), never having fitted
        (``fitted``), leaves ``eligible``."""
        cfg = self.config
        placed = []
        misses = 0
        # the left surface's samples seen in the object's own frame, for its regions
        left_points, left_normals = left_surface.points @ MIRROR, left_surface.normals @ MIRROR
        batch = max(1, self.synth.config.batch // 2)
        while len(placed) < batch and misses < 4 * batch:
            counts = np.array([per_template[t.name] for t in eligible], dtype=np.float64)
            weights = np.exp(-(counts - counts.min()) / 2.0)
            t = eligible[int(rng.choice(len(eligible), p=weights / weights.sum()))]
            layout = PairLayout.draw(t.layout, right_surface.points, rng, cfg.finger_tilt_deg)
            right_mask, _ = layout.masks(right_surface.points, right_surface.normals)
            _, left_mask = layout.masks(left_points, left_normals)
            ri, li = self._index[t.right], self._index[t.left]
            right = left = None
            if min(right_mask.mean(), left_mask.mean()) >= cfg.min_region_share:   # room for a hand on each
                right = self.synth.place(ri, right_surface, rng, allowed=right_mask, fingers=layout.right_fingers)
            if right is not None:
                left = self.synth.place(li, left_surface, rng, allowed=left_mask, fingers=layout.left_fingers @ MIRROR)
            if right is None or left is None:
                misses += 1
                misfits[t.name] = misfits.get(t.name, 0) + 1
                stats.count("rejected", "does_not_fit")
                if misfits[t.name] >= cfg.misfit_limit and t.name not in fitted:
                    eligible.remove(t)
                    if not eligible:
                        break
                continue
            placed.append(((ri, *right), (li, *left), layout, t.name))
            fitted.add(t.name)
        return placed

    def _close_side(self, placed: list, surface: Surface, stats: SynthesisStats, side: str) -> dict[int, dict]:
        """Close one side's hands; the candidates that pass the one-hand filters, by pair index."""
        synth = self.synth
        hyp = synth.batch(placed)
        angles, rot, trans = synth.close(hyp, surface.sdf, surface.refine_points)
        own = SynthesisStats()
        candidates = synth.screen(hyp, angles, rot, trans, surface.sdf, surface.object_points, own)
        for reason, n in own.rejected.items():
            stats.count("rejected", f"{side}_{reason}", n)
        return {c["index"]: c for c in candidates}

    # -- the pair filters ------------------------------------------------------------------
    def _accept(self, pairs: list, placed: list, n_pairs: int, kept: list, kept_keypoints: list,
                per_template: dict, stability: physics.DropTest, stats: SynthesisStats) -> None:
        cfg = self.config
        faces_r = self.synth.faces
        for k, right, left in pairs:
            if len(kept) >= n_pairs:
                return
            name = placed[k][3]
            left_vertices = left["vertices"] @ MIRROR
            keypoints = np.concatenate([right["keypoints"], left["keypoints"] @ MIRROR])
            if kept_keypoints:
                gaps = np.linalg.norm(np.stack(kept_keypoints) - keypoints, axis=-1).mean(-1)
                if float(gaps.min()) * 100.0 < cfg.dedup_cm:
                    stats.count("rejected", "duplicate")
                    continue
            # the wrists (keypoint 0): the right one on the body's right of the left one
            if float((right["keypoints"][0] - left["keypoints"][0] @ MIRROR) @ placed[k][2].right) < 0:
                stats.count("rejected", "arms_crossed")
                continue
            # The pair as it is stored (float32 parameters) and read back: the checks run on
            # that, and the drop test also on the hands as closed, since a hold that a rounding
            # of the vertices breaks is no hold.
            grasp_r, grasp_l = self._stored_grasps(right, left)
            with torch.no_grad():
                read_r = self.hands["right"].skin_grasp(grasp_r).vertices[0].double().numpy()
                read_l = self.hands["left"].skin_grasp(grasp_l).vertices[0].double().numpy()
            try:
                between = metrics.hand_hand_penetration(read_r, faces_r, read_l, self.left_faces)
            except ValueError:
                stats.count("rejected", "hands_not_closed")
                continue
            if between.depth_mm > cfg.max_hand_depth_mm:
                stats.count("rejected", "hands_interpenetrate")
                continue
            both_faces = np.concatenate([faces_r, self.left_faces + len(read_r)])
            readings = []
            for both in (np.concatenate([read_r, read_l]), np.concatenate([right["vertices"], left_vertices])):
                (d,) = stability.displacement(both, both_faces, (cfg.sim_steps,), stop_above=cfg.max_displacement_cm)
                readings.append(d)
                if not d <= cfg.max_displacement_cm:
                    break
            if not all(d <= cfg.max_displacement_cm for d in readings):
                stats.count("rejected", "unstable")
                continue
            moved = readings[0]                  # the stored pair's
            scores = {"hand_hand_depth_mm": between.depth_mm, "sim_displacement_cm": moved,
                      "max_depth_mm": max(right["scores"]["max_depth_mm"], left["scores"]["max_depth_mm"]),
                      "right_depth_mm": right["scores"]["max_depth_mm"],
                      "left_depth_mm": left["scores"]["max_depth_mm"]}
            grasp_r.scores, grasp_l.scores = dict(scores), dict(scores)
            kept.append((grasp_r, grasp_l, name, scores))
            kept_keypoints.append(keypoints)
            per_template[name] += 1
            stats.count("accepted", name)
