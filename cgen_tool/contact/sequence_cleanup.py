"""Clean up a two-hand sequence: the hands out of each other, their contacts kept, the motion smooth.

Captured and fitted hands pass into each other by millimetres to centimetres where they
touch (marker noise, a fitted hand's other proportions). :func:`clean_up_sequence` moves both
hands of every frame a little, all frames at once, minimising (distances in mm)

    λp Σ max(-d, 0)                    no watched vertex inside the other hand (both ways)
  + λt Σ_f max(gap_f, 0)               a frame whose hands touched, or nearly, still touches
  + λc Σ_{f, held part} max(d_part, 0) ... and so does each part that touched (_held_parts)
  + λk |Δ|²                            stay near the input (translation in mm, rotations in cm of arc)
  + λs Σ ρ(Δ²_t (x - x_input))         corrections change smoothly over time (keypoints)
  + λm Σ ρ(Δ²_t x)                     and the motion is no rougher than it was
  + λl max(limits(θ) - limits(θ_input), 0)   no finger bent further outside its limits

with ``d`` the :class:`~cgen_tool.contact.hand_hand.HandHandTerm` distances and ``ρ`` a
smoothness cost that is squared for small second differences and about linear for large
ones (:func:`_robust`), so a press that lasts a frame or two is still taken out. Each hand's
SDF is built at its mean shape over the sequence (a subject's shape does not change during a
capture).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from cgen_tool.contact.hand_hand import WATCH_PER_PART, HandHandDistances, HandHandTerm
from cgen_tool.core.hand_layout import NUM_JOINTS
from cgen_tool.core.sequence import HandTrack, TwoHandSequence
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.hand.sdf_cache import cached_hand_sdf

M_TO_MM = 1000.0
# Hands this close (metres) count as touching, as the contact metric's tolerance.
TOUCHING_M = 0.002
FINAL_LR = 0.05
# The report counts a frame as inside when a vertex is this deep (metres): skin pressed on skin.
INSIDE_M = 0.001


@dataclass(frozen=True)
class CleanUpSettings:
    """How the clean-up trades penetration, contact, fidelity and smoothness (weights per mm)."""

    snap_m: float = 0.003        # near-contacts within this distance snap to touching
    steps: int = 200
    lr_trans_m: float = 3e-4     # Adam step of the translations, metres (decays to FINAL_LR of it)
    lr_rot: float = 3e-3         # Adam step of the joint rotations, radians
    w_penetration: float = 1.0   # per mm of each watched vertex inside the other hand
    w_touch: float = 1.0         # a frame whose hands touched keeps touching
    w_contact: float = 0.1       # ... and so does each part that touched (see _held_parts)
    w_keep: float = 0.02
    w_smooth: float = 0.1
    w_motion: float = 0.1
    w_limits: float = 1e4        # per squared radian outside the limits (1 cm of arc = 0.1 rad at 10 cm)
    per_part: int = WATCH_PER_PART


@dataclass(frozen=True)
class CleanUpReport:
    """Frames with both hands, before and after, as the term measures them (watched vertices)."""

    frames_together: int
    inside_before: int           # frames with a watched vertex more than INSIDE_M inside the other hand
    inside_after: int
    deepest_before_mm: float
    deepest_after_mm: float
    touching_before: int         # frames whose hands touch or interpenetrate (within TOUCHING_M)
    touching_kept: int           # of those, the frames still touching after

    def summary(self) -> str:
        if not self.frames_together:
            return "clean-up: no frame has both hands; nothing to do"
        return (f"clean-up over {self.frames_together} two-hand frames: hands over {INSIDE_M * 1000:g} mm inside each other in "
                f"{self.inside_before} -> {self.inside_after} frames (deepest {self.deepest_before_mm:.1f} -> "
                f"{self.deepest_after_mm:.1f} mm); touching kept in {self.touching_kept} of {self.touching_before}")


class _Hand:
    """One track's input and its corrections, as tensors."""

    def __init__(self, hand: HandModel, track: HandTrack, per_part: int):
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype)  # noqa: E731
        self.hand, self.track = hand, track
        self.pose0, self.shape, self.trans0 = t(track.pose), t(track.shape), t(track.trans)
        self.present = torch.as_tensor(track.present)
        mean_shape = self.shape[self.present].mean(0, keepdim=True)
        if np.ptp(track.shape[track.present], axis=0).max() == 0:   # one shape throughout: rest it once
            self.shape = mean_shape
        self.sdf = cached_hand_sdf(hand, mean_shape)
        self.watch = hand.spread_vertices(per_part, mean_shape)
        self.d_pose = torch.zeros_like(self.pose0, requires_grad=True)
        self.d_trans = torch.zeros_like(self.trans0, requires_grad=True)
        with torch.no_grad():
            self.keypoints0 = self.posed(False).keypoints
            self.limits0 = hand.limit_violation(self.pose0)

    def pose(self, corrected: bool = True) -> torch.Tensor:
        return self.pose0 + self.d_pose if corrected else self.pose0

    def posed(self, corrected: bool = True) -> HandPose:
        """The hand in every frame, its watched vertices alone (see :meth:`HandHandTerm.distances`)."""
        return self.hand.skin(self.pose(corrected), self.shape, self.trans0 + self.d_trans if corrected else self.trans0,
                              only=self.watch)

    def track_out(self) -> HandTrack:
        keep = self.track.present[:, None]
        pose = np.where(keep, self.pose().detach().double().numpy(), self.track.pose)
        trans = np.where(keep, (self.trans0 + self.d_trans).detach().double().numpy(), self.track.trans)
        return HandTrack(pose, self.track.shape.copy(), trans, self.track.present.copy(), self.track.hand)


def _frames(posed: HandPose, index: torch.Tensor) -> HandPose:
    return HandPose(*(getattr(posed, name)[index] for name in ("vertices", "joint_rotations", "joint_positions",
                                                                 "keypoints")))


def _part_nearest(distances: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``[B, N]`` distances of watched vertices and ``[N]`` their parts -> ``[B, 16]``: each
    part's nearest watched vertex (inf for a part with none)."""
    nearest = torch.full((len(distances), NUM_JOINTS), np.inf, dtype=distances.dtype)
    return nearest.scatter_reduce(1, labels.expand(len(distances), -1), distances, reduce="amin")


def _held_parts(nearest: torch.Tensor, depth: torch.Tensor, snap_m: float) -> torch.Tensor:
    """``[B, 16]`` the parts whose contact the clean-up keeps: those touching or inside the
    other hand at input, and, in frames where the hands do not interpenetrate, those within
    ``snap_m`` (they snap to touching). In a frame pushed ``D`` deep, a part merely near is
    near because of the push and ends about ``D`` away once the hands are apart: it is left free."""
    return (nearest <= 0) | ((depth[:, None] <= 0) & (nearest < snap_m))


def _off(distances: torch.Tensor, labels: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
    """Metres by which the held parts are off the other hand, summed."""
    nearest = _part_nearest(distances, labels)
    return torch.where(held, torch.relu(nearest), torch.zeros_like(nearest)).sum()


def _robust(second_mm: torch.Tensor, knee_mm: float = 1.0) -> torch.Tensor:
    """Squared below ``knee_mm``, about linear beyond (Charbonnier): a smoothness cost whose pull
    is bounded, so it evens out small wobbles but never holds a hand inside the other one
    where the hands press together in a frame or two."""
    return knee_mm * (torch.sqrt(second_mm ** 2 + knee_mm ** 2) - knee_mm) * 2


def _smooth_mask(present: torch.Tensor) -> torch.Tensor:
    """``[F - 2]``: frames f - 1, f, f + 1 all present (where a second difference means something)."""
    return present[:-2] & present[1:-1] & present[2:]


def clean_up_sequence(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel],
                      settings: CleanUpSettings = CleanUpSettings(),
                      progress: Callable[[int], None] | None = None) -> tuple[TwoHandSequence, CleanUpReport]:
    """The sequence with its hands moved out of each other (see the module's docstring), and
    what changed. A sequence without a frame holding both hands comes back as it was.
    ``progress(steps)`` is called after each optimisation step."""
    tracks = sequence.tracks
    if not ({"right", "left"} <= set(tracks)) or not (tracks["right"].present & tracks["left"].present).any():
        return sequence, CleanUpReport(0, 0, 0, 0.0, 0.0, 0, 0)
    right, left = (_Hand(hand_for(side), tracks[side], settings.per_part) for side in ("right", "left"))
    term = HandHandTerm(right.sdf, left.sdf, right.watch, left.watch)
    together = torch.nonzero(right.present & left.present)[:, 0]

    def distances(corrected: bool, reach) -> HandHandDistances:
        return term.distances(_frames(right.posed(corrected), together), _frames(left.posed(corrected), together),
                              reach, watched_only=True)

    with torch.no_grad():
        before = distances(False, 2 * settings.snap_m)
    parts_a, parts_b = (h.hand.part_labels[h.watch] for h in (right, left))
    held_a = _held_parts(_part_nearest(before.a_in_b, parts_a), before.depth(), settings.snap_m)
    held_b = _held_parts(_part_nearest(before.b_in_a, parts_b), before.depth(), settings.snap_m)
    touching = before.gap() < settings.snap_m           # [B] frames whose hands touch, or nearly
    # Exact distances in those frames, depths only elsewhere.
    reach = (torch.where(touching[:, None], 2 * settings.snap_m, 0.0),) * 2
    hands = (right, left)
    optimiser = torch.optim.Adam([{"params": [h.d_trans for h in hands], "lr": settings.lr_trans_m},
                                  {"params": [h.d_pose for h in hands], "lr": settings.lr_rot}])
    bases = [group["lr"] for group in optimiser.param_groups]
    for step in range(settings.steps):
        # cosine decay of the steps from 1 to FINAL_LR of the start: the corrections settle
        decay = FINAL_LR + (1 - FINAL_LR) * 0.5 * (1 + np.cos(np.pi * step / settings.steps))
        for group, base in zip(optimiser.param_groups, bases):
            group["lr"] = base * decay
        optimiser.zero_grad()
        posed = [h.posed() for h in hands]
        d = term.distances(*(_frames(p, together) for p in posed), reach, watched_only=True)
        loss = settings.w_penetration * M_TO_MM * d.penetration().sum()
        loss = loss + settings.w_touch * M_TO_MM * (torch.relu(d.gap()) * touching).sum()
        loss = loss + settings.w_contact * M_TO_MM * (_off(d.a_in_b, parts_a, held_a) + _off(d.b_in_a, parts_b, held_b))
        for h, p in zip(hands, posed):
            present = h.present[:, None].to(h.pose0.dtype)
            keep = (M_TO_MM * h.d_trans) ** 2 + 0.1 * ((100.0 * h.d_pose) ** 2).sum(1, keepdim=True) / 16
            loss = loss + settings.w_keep * (present * keep).sum()
            offset = M_TO_MM * (p.keypoints - h.keypoints0)                              # [F, 21, 3] mm
            jerk = offset[:-2] - 2 * offset[1:-1] + offset[2:]
            keypoints = M_TO_MM * p.keypoints
            motion = keypoints[:-2] - 2 * keypoints[1:-1] + keypoints[2:]
            loss = loss + (((settings.w_smooth * _robust(jerk) + settings.w_motion * _robust(motion)).sum((1, 2)))
                           * _smooth_mask(h.present)).sum()
            worse = torch.relu(h.hand.limit_violation(h.pose()) - h.limits0) * h.present
            loss = loss + settings.w_limits * worse.sum()
        loss.backward()
        optimiser.step()
        if progress is not None:
            progress(step + 1)

    with torch.no_grad():
        after = distances(True, 2 * settings.snap_m)
    touching_before = before.gap() < TOUCHING_M
    report = CleanUpReport(
        frames_together=len(together),
        inside_before=int((before.depth() > INSIDE_M).sum()), inside_after=int((after.depth() > INSIDE_M).sum()),
        deepest_before_mm=float(before.depth().max()) * M_TO_MM, deepest_after_mm=float(after.depth().max()) * M_TO_MM,
        touching_before=int(touching_before.sum()),
        touching_kept=int((touching_before & (after.gap() < TOUCHING_M)).sum()))
    cleaned = dict(tracks)
    cleaned.update(right=right.track_out(), left=left.track_out())
    return TwoHandSequence(sequence.fps, cleaned, sequence.source), report
