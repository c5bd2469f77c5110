"""The contact solver: fit an articulated hand to ContactGen maps (C, P, D) on an object.

Loss (ContactGen, Sec. 3.3), per hand:
    λc Σ_i ĉ_i |SDF_{p̂_i}(o_i)|                 contact points touch their assigned part
  + λd Σ_i ĉ_i (1 - cos(d(o_i), d̂_i))           ... from the predicted direction
  + λp Σ_b Σ_i max(-SDF_b(o_i), 0)              no part penetrates the object
  + λr |θ|²                                     stay near rest
and beyond the paper
  + λs Σ max(-SDF_b(v), 0) over hand vertices v of non-adjacent parts b   (no finger-finger clipping)
  + λo Σ max(-SDF_object(v) - a, 0) over hand vertices v, given the object  (no hand deeper than a in it)
and, given the object, the fingers closed onto it at the end (:mod:`cgen_tool.contact.closing`).

Two stages as in the paper: global rotation and translation from several starts derived
from the maps (each sample keeps its best start once they have settled), then the finger
pose as well. Finger angles live in the anatomical (flexion, abduction, twist) space and
are projected into the joint limits after every step, so a solved hand never bends backwards.
Left hands: the object is mirrored, a right hand solved, and the result mirrored back.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
import torch

from cgen_tool.contact.closing import CLOSE_DEGREES, FingerCloser
from cgen_tool.contact.maps import maps_for_grasp, part_directions
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ContactMaps, Grasp
from cgen_tool.core.hand_layout import MIRROR, NUM_JOINTS, mirror_pose
from cgen_tool.hand.asset import parts_that_may_overlap
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.hand.sdf import PiecewiseHandSDF, pair_cutoffs
from cgen_tool.objects.sdf import ObjectSDF
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.core.presets import load_preset
from cgen_tool.hand.presets import pose_from_spec
from cgen_tool.core.rotations import matrix_to_axis_angle


# Parts further than this from a point enter the losses through their bounding sphere only.
SDF_CUTOFF = 0.02
# Hand vertices may sink this far (metres) into the object before the object term pulls
# them out: skin presses into what it holds, and a hand kept wholly outside hovers. 3 mm is
# the synthesised training grasps' depth limit. On one object of each validation family
# (20 kept of 40, bench/selection.py): 2 mm gives contact 0.98 and displacement 2.21 cm,
# 3 mm 0.99 and 2.12 cm, 6 mm 0.98 and 2.09 cm; 0 mm gave 0.92 and 2.64 cm (with the
# hold score's penetration weight at 0.6, the others at 0.3).
OBJECT_DEPTH_ALLOWED = 0.003


@dataclass(frozen=True)
class SolverPreset:
    """Quality level of the solver (``presets/solver/*.json``)."""

    name: str
    global_steps: int
    global_lr: float
    pose_steps: int
    pose_lr: float
    starts: int
    start_steps: int
    contact_points: int
    penetration_points: int
    self_points_per_part: int
    w_contact: float = 0.1
    w_direction: float = 0.01
    w_penetration: float = 3.0
    w_regular: float = 0.01
    w_self: float = 3.0
    w_object: float = 3.0
    object_depth_m: float = OBJECT_DEPTH_ALLOWED   # how far the skin may press into what it holds
    close_degrees: float = CLOSE_DEGREES             # how far the fitted fingers may close onto the object; 0: not

    def __post_init__(self):
        if not 0 <= self.start_steps <= self.global_steps:
            raise CgenError(f"solver preset '{self.name}': start_steps must lie in 0..global_steps ({self.global_steps})")


def load_solver_preset(name: str) -> SolverPreset:
    spec = load_preset("solver", name)
    known = {f.name for f in fields(SolverPreset)}
    values = {k: v for k, v in spec.items() if k in known}
    try:
        return SolverPreset(name=name, **values)
    except TypeError as exc:
        raise CgenError(f"solver preset '{name}': {exc}")


@dataclass
class SolverInput:
    """One object's points and a batch of B maps on them, as tensors."""

    points: torch.Tensor     # [N, 3]
    normals: torch.Tensor    # [N, 3]
    contact: torch.Tensor    # [B, N]
    part: torch.Tensor       # [B, N] long
    direction: torch.Tensor  # [B, N, 3]


def check_maps(maps: list[ContactMaps]) -> None:
    """Reject inputs that would give a garbage hand, with a message saying why."""
    if not maps:
        raise CgenError("no contact maps to solve")
    n = len(maps[0].points)
    for k, m in enumerate(maps):
        if not (len(m.points) == len(m.normals) == len(m.contact) == len(m.part) == len(m.direction) == n):
            raise CgenError(f"maps of sample {k}: points, normals, contact, part and direction must all have "
                            f"{n} entries")
        for name in ("points", "normals", "contact", "direction"):
            if not np.isfinite(getattr(m, name)).all():
                raise CgenError(f"maps of sample {k}: {name} contain NaN or infinite values")
        if m.part.min() < 0 or m.part.max() >= NUM_JOINTS:
            raise CgenError(f"maps of sample {k}: part labels must lie in 0..{NUM_JOINTS - 1}")
        if float(np.clip(m.contact, 0, 1).sum()) < 1.0:
            raise CgenError(f"maps of sample {k}: the contact map is empty (nothing to touch)")


def _mirror_maps(m: ContactMaps) -> ContactMaps:
    return ContactMaps(points=m.points @ MIRROR, normals=m.normals @ MIRROR, contact=m.contact,
                       part=m.part, direction=m.direction @ MIRROR)


def _to_input(maps: list[ContactMaps], dtype: torch.dtype) -> SolverInput:
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
    return SolverInput(
        points=t(maps[0].points), normals=t(maps[0].normals),
        contact=t(np.stack([np.clip(m.contact, 0, 1) for m in maps])),
        part=torch.as_tensor(np.stack([m.part for m in maps]), dtype=torch.long),
        direction=t(np.stack([m.direction for m in maps])),
    )


class ContactSolver:
    """Reusable solver for one hand (right; left is solved by mirroring) at one shape."""

    def __init__(self, hand: HandModel, shape: torch.Tensor | None = None, sdf: PiecewiseHandSDF | None = None):
        if hand.side != "right":
            raise ValueError("ContactSolver works on the right hand; left grasps are solved mirrored")
        self.hand = hand
        self.shape = hand.default_shape() if shape is None else shape.to(hand.dtype)
        self.sdf = sdf or cached_hand_sdf(hand, self.shape)
        self.closer = FingerCloser.for_hand(hand, self.shape, self.sdf)
        rest_vertices, _ = hand.rest(self.shape)
        labels = hand.part_labels
        self.palm_centre = rest_vertices[0, labels == 0].mean(0)
        self.rest_wrist = hand.rest(self.shape)[1][0, 0]
        self.initial_angles = hand.angles(pose_from_spec(load_preset("poses", "relaxed"), hand, "relaxed"))[0]
        self._self_points: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    # -- public -----------------------------------------------------------------------
    def solve(self, maps: list[ContactMaps], side: str = "right", preset: SolverPreset | str = "balanced",
              seed: int = 0, object_sdf: ObjectSDF | None = None) -> list[Grasp]:
        """One grasp per map, each with its own scores. With the object's ``object_sdf`` (in the
        maps' frame), hand vertices inside the object are penalised too: the maps' points
        alone are about a centimetre apart on a large object, and fingers slip between them."""
        return self._solve(maps, side, preset, seed, object_sdf, starts=None)

    def refine(self, grasps: list[Grasp], preset: SolverPreset | str = "balanced", seed: int = 0,
               object_sdf: ObjectSDF | None = None) -> list[Grasp]:
        """Each grasp solved again from its own pose, against the maps it makes where it now is.

        This is the artist's "re-solve" after nudging a hand: the fingers settle onto the
        surface the hand is near and out of the object, and the hand moves only as far as
        that needs (no global starts). Every grasp must carry ``maps`` (see :meth:`maps_of`)
        and all must be of one side."""
        sides = {g.side for g in grasps}
        if len(sides) != 1:
            raise CgenError(f"refine takes grasps of one side, got {', '.join(sorted(sides))}")
        side = sides.pop()
        if any(g.maps is None for g in grasps):
            raise CgenError("refine needs each grasp's contact maps")
        pose_t, trans_t = (torch.stack(values) for values in zip(*(self._in_right_frame(g) for g in grasps)))
        starts = (pose_t[:, :3], trans_t, self.hand.angles(pose_t))
        return self._solve([g.maps for g in grasps], side, preset, seed, object_sdf, starts=starts)

    def maps_of(self, grasp: Grasp, points: np.ndarray, normals: np.ndarray) -> ContactMaps:
        """The contact maps that ``grasp``'s hand makes on the object points ``[N, 3]``
        (metres, the grasp's frame): what :meth:`refine` fits the hand back onto."""
        mirrored = grasp.side == "left"   # a left hand is looked up as the mirrored right hand
        pose, trans = self._in_right_frame(grasp)
        posed = self.hand.skin(pose[None], self.shape, trans[None])
        maps = maps_for_grasp(points @ MIRROR if mirrored else points, normals @ MIRROR if mirrored else normals,
                              posed, self.sdf)
        return _mirror_maps(maps) if mirrored else maps

    def _in_right_frame(self, grasp: Grasp) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pose [48], trans [3])`` of the grasp as this right hand solves it: a left one mirrored."""
        left = grasp.side == "left"
        pose = mirror_pose(grasp.pose) if left else grasp.pose
        trans = grasp.trans @ MIRROR if left else grasp.trans
        return (torch.as_tensor(np.asarray(pose), dtype=self.hand.dtype),
                torch.as_tensor(np.asarray(trans), dtype=self.hand.dtype))

    def _solve(self, maps: list[ContactMaps], side: str, preset: SolverPreset | str, seed: int,
               object_sdf: ObjectSDF | None, starts: tuple[torch.Tensor, ...] | None) -> list[Grasp]:
        if side not in ("right", "left"):
            raise CgenError(f"side must be 'right' or 'left', got '{side}'")
        preset = load_solver_preset(preset) if isinstance(preset, str) else preset
        check_maps(maps)
        if side == "left":
            maps = [_mirror_maps(m) for m in maps]
        data = _to_input(maps, self.hand.dtype)
        generator = torch.Generator().manual_seed(seed)
        inside = object_sdf
        if object_sdf is not None and side == "left":   # a left hand is solved on the mirrored object
            mirror = torch.as_tensor(MIRROR, dtype=self.hand.dtype)
            inside = lambda v: object_sdf(v @ mirror)  # noqa: E731
        rot, trans, angles, terms = self._optimise(data, preset, generator, inside, starts)
        return self.grasps(maps, side, rot, trans, angles, terms)

    def grasps(self, maps: list[ContactMaps], side: str, rot: torch.Tensor, trans: torch.Tensor,
               angles: torch.Tensor, terms: dict[str, torch.Tensor]) -> list[Grasp]:
        """Solved hands as grasps of ``side`` (the values in this right hand's frame: a left
        hand's are mirrored back), each with its maps (``maps`` as solved) and scores."""
        with torch.no_grad():
            pose_t = self.hand.pose_from_angles(rot, angles)
            posed = self.hand.skin(pose_t, self.shape, trans)
            terms = {**terms, "self_depth_mm": self.self_penetration_depth(posed) * 1000.0}
        pose = pose_t.numpy().astype(np.float64)
        trans_np = trans.detach().numpy().astype(np.float64)
        grasps = []
        for k, m in enumerate(maps):
            p, t = pose[k], trans_np[k]
            if side == "left":
                p, t = mirror_pose(p), t @ MIRROR
            scores = {name: float(value[k]) for name, value in terms.items()}
            grasps.append(Grasp(side=side, pose=p, shape=self.shape[0].detach().numpy().astype(np.float64),
                                trans=t, hand=self.hand.asset.name,
                                maps=_mirror_maps(m) if side == "left" else m, scores=scores))
        return grasps

    def self_penetration_depth(self, posed: HandPose) -> torch.Tensor:
        """``[B]`` metres of the deepest hand vertex inside a part its skin may not overlap
        (:func:`~cgen_tool.hand.asset.parts_that_may_overlap`): how far fingers pass
        through each other or the palm. 0 when they do not."""
        allowed = torch.as_tensor(parts_that_may_overlap())[self.hand.part_labels]     # [V, 16]
        d = self.sdf.part_distances(posed.vertices, posed, cutoff=pair_cutoffs(~allowed, dtype=self.hand.dtype))
        d = d.masked_fill(allowed[None], 1.0)
        return torch.clamp(-d.amin((1, 2)), min=0.0)

    # -- starts -----------------------------------------------------------------------
    def global_starts(self, data: SolverInput, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``count`` (rotation [B, K, 3], translation [B, K, 3]) guesses per sample from its maps.

        The first reads the hand's placement off the maps: each contact point's part and
        direction name a point on the (initially posed) hand surface, found by casting a
        ray from that part's joint; a weighted Kabsch fit aligns those hand points with
        the object points. The others put the palm facing the object where the palm is
        predicted to touch, fingers along the contact region's principal axes.
        """
        rots, transs = [], []
        anchors = self._surface_anchors(data)
        for s, (c, part) in enumerate(zip(data.contact, data.part)):
            candidates = []
            hand_pts, obj_pts, w = anchors[s]
            if len(w) >= 3:
                candidates.append(_kabsch(hand_pts, obj_pts, w))
            candidates += self._palm_facing_starts(data, c, part)
            r_list, t_list = [], []
            for rot, shift in (candidates * count)[:count]:
                # the skin rotates about the wrist joint: x' = R (x - J0) + J0 + trans
                j0 = self.rest_wrist
                r_list.append(matrix_to_axis_angle(rot))
                t_list.append(shift + rot @ j0 - j0)
            rots.append(torch.stack(r_list))
            transs.append(torch.stack(t_list))
        return torch.stack(rots), torch.stack(transs)

    def _surface_anchors(self, data: SolverInput, min_contact: float = 0.4, limit: int = 256):
        """Per sample: hand surface points (initial pose, canonical frame) named by the maps,
        the object points they should touch, and weights. The hand point of a contact is the
        vertex of its part seen from the part's joint in the predicted direction."""
        with torch.no_grad():
            posed = self.hand.skin(self.hand.pose_from_angles(torch.zeros(1, 3, dtype=self.hand.dtype),
                                                              self.initial_angles[None]), self.shape)
        vertices, labels = posed.vertices[0], self.hand.part_labels
        out = []
        for c, part, direction in zip(data.contact, data.part, data.direction):
            idx = torch.nonzero(c >= min_contact)[:, 0]
            idx = idx[c[idx].argsort(descending=True)[:limit]]
            p = part[idx]
            origin = posed.joint_positions[0, p]                                       # [n, 3]
            ray = (posed.joint_rotations[0, p] @ direction[idx][..., None])[..., 0]
            seen = vertices[None] - origin[:, None]                                    # [n, V, 3]
            cos = (seen * ray[:, None]).sum(-1) / seen.norm(dim=-1).clamp(min=1e-9)
            cos = torch.where(labels[None] == p[:, None], cos, torch.full_like(cos, -2.0))
            out.append((vertices[cos.argmax(1)], data.points[idx], c[idx] ** 2))
        return out

    def _palm_facing_starts(self, data: SolverInput, c: torch.Tensor, part: torch.Tensor):
        w = c * (part == 0)
        if w.sum() < 1.0:
            w = c
        centre = (w[:, None] * data.points).sum(0) / w.sum()
        normal = (w[:, None] * data.normals).sum(0)
        if normal.norm() < 1e-3 * w.sum():
            normal = centre - data.points.mean(0)
        normal = normal / normal.norm().clamp(min=1e-9)
        axes = _principal_axes(data.points, c, normal)
        starts = []
        for x in (axes[0], -axes[0], axes[1], -axes[1]):
            rot = torch.stack([x, normal, torch.linalg.cross(x, normal)], 1)  # back of the hand away from the object
            starts.append((rot, centre + 0.012 * normal - rot @ self.palm_centre))
        return starts

    # -- optimisation -----------------------------------------------------------------
    def _optimise(self, data: SolverInput, preset: SolverPreset, generator: torch.Generator,
                  object_sdf: Callable[[torch.Tensor], torch.Tensor] | None = None,
                  starts: tuple[torch.Tensor, ...] | None = None):
        """Both stages from the maps' global starts; with ``starts`` (rotation [B, 3],
        translation [B, 3], angles [B, 15, 3]) only the second, from there."""
        return self.fit(*self.prepare(data, preset, generator, starts), preset, object_sdf,
                        global_stage=starts is None)

    def prepare(self, data: SolverInput, preset: SolverPreset, generator: torch.Generator,
                starts: tuple[torch.Tensor, ...] | None = None):
        """``(targets, rotations [B k, 3], translations [B k, 3], angles [B k, 15, 3], k)``: what
        :meth:`fit` starts from, ``k`` starts per sample (1 with given ``starts``), sample-major."""
        b, n = data.contact.shape
        k = 1 if starts is not None else preset.starts
        targets = _Targets.pick(data, preset, generator).repeat(k)
        if starts is None:
            rot0, trans0 = self.global_starts(data, k)
            angles = self.initial_angles.expand(b * k, -1, -1).clone()
        else:
            rot0, trans0, angles = (t.detach().clone() for t in starts)
        return targets, rot0.reshape(b * k, 3), trans0.reshape(b * k, 3), angles, k

    def fit(self, targets: "_Targets", rot0: torch.Tensor, trans0: torch.Tensor, angles: torch.Tensor, k: int,
            preset: SolverPreset, object_sdf: Callable[[torch.Tensor], torch.Tensor] | None = None,
            global_stage: bool = True, coupling: Callable[[HandPose], torch.Tensor] | None = None):
        """The descent: with ``global_stage``, rotation and translation from each of the ``k``
        starts of every sample, then its best start alone; then the finger pose too. ``coupling``
        (posed hands -> ``[B]`` metres, weighed as penetration) ties samples together once each
        has one start left: the two hands of a pair kept out of each other. Given ``object_sdf``
        and no ``coupling``, the fingers are closed onto the object last (a pair's are not: a
        finger would close into the other hand)."""
        b = len(rot0) // k
        self_idx, self_cut = self._self_sample(preset.self_points_per_part)
        rot = rot0.clone().requires_grad_(True)
        trans = trans0.clone().requires_grad_(True)
        coupled = not global_stage or k == 1

        def loss_terms(use_self: bool) -> dict[str, torch.Tensor]:
            pose = self.hand.pose_from_angles(rot, angles)
            posed = self.hand.skin(pose, self.shape, trans)   # one shape: blended once, broadcast
            # One lookup for every query: contact points, penetration points, hand vertices.
            pts = [targets.contact_points, targets.penetration_points]
            cutoff = [targets.contact_cutoff, targets.penetration_cutoff]
            if use_self:
                pts.append(posed.vertices[:, self_idx])
                cutoff.append(self_cut.expand(len(rot), -1, -1))
            sdf = self.sdf.part_distances(torch.cat(pts, 1), posed, cutoff=torch.cat(cutoff, 1))
            m, p = targets.contact_points.shape[1], targets.penetration_points.shape[1]
            own = torch.gather(sdf[:, :m], 2, targets.contact_part[..., None])[..., 0]
            d = part_directions(targets.contact_points, posed, targets.contact_part)
            w = targets.contact_weight
            terms = {
                "contact": (w * own.abs()).sum(1),
                "direction": (w * (1 - (d * targets.contact_direction).sum(-1))).sum(1),
                "penetration": torch.relu(-sdf[:, m:m + p]).sum((1, 2)),
                "regular": (angles ** 2).sum((1, 2)),
            }
            if use_self:
                # skipped pairs hold the sphere bound, which may be negative: count looked-up ones only
                terms["self"] = (torch.relu(-sdf[:, m + p:]) * (self_cut == 0)).sum((1, 2))
            if object_sdf is not None:
                terms["object"] = torch.relu(-object_sdf(posed.vertices[:, self_idx]) - preset.object_depth_m).sum(1)
            if coupling is not None and coupled:
                terms["hand_hand"] = coupling(posed)
            return terms

        def total(terms: dict[str, torch.Tensor]) -> torch.Tensor:
            w = {"contact": preset.w_contact, "direction": preset.w_direction, "penetration": preset.w_penetration,
                 "regular": preset.w_regular, "self": preset.w_self, "object": preset.w_object,
                 "hand_hand": preset.w_penetration}
            return sum(w[name] * value for name, value in terms.items())

        def descend(rotations: list[torch.Tensor], steps: int, lr: float, fingers: bool) -> None:
            # Translations in metres move ten times slower than rotations in radians.
            opt = Adam([(rotations, lr), ([trans], 0.1 * lr)])
            for _ in range(steps):
                opt.zero_grad()
                total(loss_terms(fingers)).sum().backward()
                opt.step()
                if fingers:
                    with torch.no_grad():
                        angles.copy_(self.hand.limits.clamp(angles))

        if global_stage:
            # Stage 1: global rotation and translation from every start; each sample keeps its
            # best start once they have settled, and only that one runs to the end.
            descend([rot], preset.start_steps, preset.global_lr, fingers=False)
            with torch.no_grad():
                best = total(loss_terms(False)).reshape(b, k).argmin(1) + torch.arange(b) * k
            rot, trans = (t.detach()[best].clone().requires_grad_(True) for t in (rot, trans))
            angles = angles[best].clone()
            targets = targets.take(best)
            coupled = True
            descend([rot], preset.global_steps - preset.start_steps, preset.global_lr, fingers=False)

        # Stage 2: everything, with the finger angles projected into the limits.
        angles.requires_grad_(True)
        descend([rot, angles], preset.pose_steps, preset.pose_lr, fingers=True)
        if object_sdf is not None and coupling is None and preset.close_degrees > 0:
            angles = self.closer.close(rot.detach(), trans.detach(), angles.detach(), object_sdf, preset.close_degrees)
        with torch.no_grad():
            terms = loss_terms(True)
            terms["loss"] = total(terms)
        return rot.detach(), trans.detach(), angles.detach(), terms

    def _self_sample(self, per_part: int) -> tuple[torch.Tensor, torch.Tensor]:
        """A fixed subset of vertices per part, spread evenly over it (farthest point sampling
        at rest: no stretch of a finger goes unwatched), and their SDF cutoffs ``[1, S, 16]``:
        0 for the parts each may not enter (exact for depth), -inf (skipped) for the others."""
        if per_part not in self._self_points:
            idx = self.hand.spread_vertices(per_part, self.shape)
            allowed = torch.as_tensor(parts_that_may_overlap())[self.hand.part_labels[idx]]
            self._self_points[per_part] = (idx, pair_cutoffs(~allowed, dtype=self.hand.dtype)[None])
        return self._self_points[per_part]


class Adam:
    """Adam (Kingma and Ba, 2015) with torch.optim.Adam's defaults and its arithmetic, over
    ``(tensors, learning rate)`` groups. The solver steps its own: torch.optim's first step in a
    process imports torch._dynamo, some 2.3 s of CPU, and every forked solve worker (and every
    fresh CLI) paid it again on tensors that need none of it.

    >>> x = torch.tensor([1.0], requires_grad=True)
    >>> opt = Adam([([x], 0.1)])
    >>> (x ** 2).sum().backward(); opt.step()
    >>> round(x.item(), 6)   # the first step moves each value by the learning rate
    0.9
    """

    BETAS = (0.9, 0.999)
    EPS = 1e-8

    def __init__(self, groups: list[tuple[list[torch.Tensor], float]]):
        self.groups = groups
        self.steps = 0
        self.moments = {id(p): (torch.zeros_like(p), torch.zeros_like(p)) for params, _ in groups for p in params}

    def zero_grad(self) -> None:
        for params, _ in self.groups:
            for p in params:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.steps += 1
        (b1, b2), t = self.BETAS, self.steps
        root_correction = (1 - b2 ** t) ** 0.5
        for params, lr in self.groups:
            for p in params:
                if p.grad is None:
                    continue
                mean, square = self.moments[id(p)]
                mean.lerp_(p.grad, 1 - b1)
                square.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                p.addcdiv_(mean, (square.sqrt() / root_correction).add_(self.EPS), value=-lr / (1 - b1 ** t))


@dataclass
class _Targets:
    """What the losses compare the hand with, per hand in the batch: the M most confident
    contact points with their weight, part and direction, and P points that must stay
    outside the hand, each with its SDF cutoffs (see ``PiecewiseHandSDF.part_distances``)."""

    contact_points: torch.Tensor       # [B, M, 3]
    contact_weight: torch.Tensor       # [B, M]
    contact_part: torch.Tensor         # [B, M] long
    contact_direction: torch.Tensor    # [B, M, 3]
    contact_cutoff: torch.Tensor       # [B, M, 16]: near lookup of the own part only
    penetration_points: torch.Tensor   # [B, P, 3]
    penetration_cutoff: torch.Tensor   # [B, P, 16]: 0, exact for depth

    @classmethod
    def pick(cls, data: SolverInput, preset: SolverPreset, generator: torch.Generator) -> "_Targets":
        b, n = data.contact.shape
        top = data.contact.topk(min(preset.contact_points, n), dim=1).indices                 # [B, M]
        pen_idx = torch.randperm(n, generator=generator)[: min(preset.penetration_points, n)]
        part = torch.gather(data.part, 1, top)
        own = torch.nn.functional.one_hot(part, NUM_JOINTS).bool()
        dtype = data.points.dtype
        return cls(
            contact_points=data.points[top], contact_weight=torch.gather(data.contact, 1, top), contact_part=part,
            contact_direction=torch.gather(data.direction, 1, top[..., None].expand(-1, -1, 3)),
            contact_cutoff=pair_cutoffs(own, SDF_CUTOFF, dtype),
            penetration_points=data.points[pen_idx][None].expand(b, -1, -1),
            penetration_cutoff=torch.zeros(1, len(pen_idx), NUM_JOINTS, dtype=dtype).expand(b, -1, -1),
        )

    def take(self, index: torch.Tensor) -> "_Targets":
        return _Targets(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @classmethod
    def cat(cls, first: "_Targets", second: "_Targets") -> "_Targets":
        """Both batches' targets, ``first``'s hands then ``second``'s (same M and P)."""
        return cls(**{f.name: torch.cat([getattr(first, f.name), getattr(second, f.name)]) for f in fields(cls)})

    def repeat(self, k: int) -> "_Targets":
        """Each hand's targets ``k`` times in a row, for ``k`` starts per sample."""
        return self.take(torch.arange(len(self.contact_points)).repeat_interleave(k))


def _principal_axes(points: torch.Tensor, weights: torch.Tensor, normal: torch.Tensor) -> list[torch.Tensor]:
    """The two principal axes of the weighted points in the plane perpendicular to ``normal``."""
    w = weights / weights.sum()
    centred = points - (w[:, None] * points).sum(0)
    flat = centred - (centred @ normal)[:, None] * normal
    cov = (w[:, None] * flat).T @ flat
    _, vectors = torch.linalg.eigh(cov)
    first = vectors[:, 2] - (vectors[:, 2] @ normal) * normal
    first = first / first.norm().clamp(min=1e-9)
    second = torch.linalg.cross(normal, first)
    return [first, second]


def _kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation R and shift t minimising Σ w |R source + t - target|² (no reflection)."""
    w = weights / weights.sum()
    mu_s, mu_t = (w[:, None] * source).sum(0), (w[:, None] * target).sum(0)
    cov = ((target - mu_t) * w[:, None]).T @ (source - mu_s)
    u, _, vt = torch.linalg.svd(cov)
    fix = torch.diag(torch.tensor([1.0, 1.0, float(torch.sign(torch.linalg.det(u @ vt)))], dtype=source.dtype))
    rot = u @ fix @ vt
    return rot, mu_t - rot @ mu_s
