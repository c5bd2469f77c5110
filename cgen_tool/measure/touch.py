"""Where two hands touch, per vertex and frame: a sequence stage's ``contact`` primvar and
the colours of its previews.

A vertex's contact is 1 inside the other hand or on its surface and falls linearly to 0 at
:data:`TOUCH_M` from it: the same 2 mm within which the metrics count two surfaces as touching.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from cgen_tool.core.sequence import TwoHandSequence
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.measure.metrics import CONTACT_TOLERANCE_M, signed_distances

TOUCH_M = CONTACT_TOLERANCE_M


def skinned_tracks(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel]) -> dict[str, HandPose]:
    """``{side: HandPose}`` each hand skinned in every frame (a batch of F; frames where the
    hand is absent hold whatever its zero parameters pose)."""
    out = {}
    for side, track in sequence.tracks.items():
        hand = hand_for(side)
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype)  # noqa: E731
        with torch.no_grad():
            out[side] = hand.skin(t(track.pose), t(track.shape), t(track.trans))
    return out


def posed_tracks(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel]) -> dict[str, np.ndarray]:
    """``{side: [F, V, 3]}`` each hand's skinned vertices over the frames (metres)."""
    return {side: posed.vertices.double().numpy() for side, posed in skinned_tracks(sequence, hand_for).items()}


def touch_weights(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, reach_m: float = TOUCH_M) -> np.ndarray:
    """``[N]`` in 0..1: 1 for ``points [N, 3]`` inside the closed mesh or on it, falling to 0 at ``reach_m``."""
    return np.clip(1.0 - signed_distances(points, vertices, faces) / reach_m, 0.0, 1.0)


def frame_contacts(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel], posed: dict[str, np.ndarray],
                   frame: int) -> dict[str, np.ndarray]:
    """``{side: [V]}`` each present hand's contact with the other hand at ``frame`` (zeros when alone)."""
    here = [side for side, track in sequence.tracks.items() if track.present[frame]]
    out = {}
    for side in here:
        others = [s for s in here if s != side]
        out[side] = (touch_weights(posed[side][frame], posed[others[0]][frame], hand_for(others[0]).faces.numpy())
                     if others else np.zeros(len(posed[side][frame])))
    return out


def sequence_contacts(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel],
                      posed: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``{side: [F, V]}`` float32 contact of every hand in every frame (0 where it is absent)."""
    posed = posed_tracks(sequence, hand_for) if posed is None else posed
    out = {side: np.zeros(posed[side].shape[:2], np.float32) for side in sequence.tracks}
    for frame in range(sequence.frames):
        for side, values in frame_contacts(sequence, hand_for, posed, frame).items():
            out[side][frame] = values
    return out
