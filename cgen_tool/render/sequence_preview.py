"""Pictures of a two-hand sequence: frames with both hands, where they touch coloured by hand.

Every frame is seen from one camera that frames the hands over all the frames drawn, so a
contact sheet or a GIF shows the motion, not a camera that follows it. Skin in contact with
the other hand (:mod:`cgen_tool.measure.touch`) is drawn in its hand's contact colour, right
red and left blue.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from cgen_tool.core.sequence import TwoHandSequence
from cgen_tool.hand.model import HandModel
from cgen_tool.measure.touch import frame_contacts, posed_tracks
from cgen_tool.render.scene import HAND_COLORS, RenderMesh, Scene, orbit_camera

PREFERRED_VIEW = (30.0, 25.0)   # azimuth and elevation (degrees) of the previews' usual view
CONTACT_COLORS = {"right": (0.85, 0.18, 0.12), "left": (0.12, 0.35, 0.88)}


def frame_meshes(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel], posed: dict[str, np.ndarray],
                 frame: int) -> list[RenderMesh]:
    """The hands present at ``frame``, their touching skin in the contact colours."""
    meshes = []
    for side, contact in frame_contacts(sequence, hand_for, posed, frame).items():
        colours = np.tile(HAND_COLORS[side], (len(contact), 1))
        colours[contact > 0] = CONTACT_COLORS[side]
        meshes.append(RenderMesh(posed[side][frame], hand_for(side).faces.numpy(), colors=colours))
    return meshes


def sequence_images(sequence: TwoHandSequence, hand_for: Callable[[str], HandModel], frames: Sequence[int],
                    width: int = 320, height: int = 240) -> list[np.ndarray]:
    """``[H, W, 3]`` uint8 pictures of ``frames``, one camera framing the hands over all of them."""
    posed = posed_tracks(sequence, hand_for)
    present = [np.concatenate([posed[s][f] for s, t in sequence.tracks.items() if t.present[f]]) for f in frames]
    everything = np.concatenate(present)
    centre = 0.5 * (everything.min(0) + everything.max(0))
    radius = float(np.linalg.norm(everything - centre, axis=1).max())
    azimuth, elevation = seam_view(sequence, posed, frames)
    camera = orbit_camera(centre, radius, azimuth, elevation, aspect=width / height)
    return [Scene(frame_meshes(sequence, hand_for, posed, f)).render(camera, width, height) for f in frames]


def seam_view(sequence: TwoHandSequence, posed: dict[str, np.ndarray], frames: Sequence[int],
              preferred: tuple[float, float] = PREFERRED_VIEW) -> tuple[float, float]:
    """``(azimuth, elevation)`` degrees of the view nearest to ``preferred`` that looks across
    the line between the two hands: where they touch is then seen edge on, between them, not
    hidden behind the nearer hand. One hand alone gets ``preferred``."""
    both = [f for f in frames if all(t.present[f] for t in sequence.tracks.values())]
    if len(sequence.tracks) < 2 or not both:
        return preferred
    axis = posed["left"][both].mean((0, 1)) - posed["right"][both].mean((0, 1))
    az, el = np.radians(preferred)
    view = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    axis = axis / max(np.linalg.norm(axis), 1e-9)
    across = view - (view @ axis) * axis
    if np.linalg.norm(across) < 1e-6:
        return preferred
    across /= np.linalg.norm(across)
    return float(np.degrees(np.arctan2(across[0], across[2]))), float(np.degrees(np.arcsin(np.clip(across[1], -1, 1))))


def spread_frames(count: int, frames: int) -> list[int]:
    """``count`` frame indices spread evenly over ``frames`` frames, first and last included."""
    return sorted({int(round(k)) for k in np.linspace(0, frames - 1, max(1, min(count, frames)))})
