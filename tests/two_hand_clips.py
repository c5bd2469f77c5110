"""Two-hand clips the tests and benchmarks make themselves: hands that meet, press into each
other and part again, as a capture's fitted hands do where they touch."""

from __future__ import annotations

import numpy as np
import torch

from cgen_tool.core.hand_layout import POSE_DIM
from cgen_tool.core.presets import load_preset
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from cgen_tool.core.sequence import HandTrack, TwoHandSequence, mirrored
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import pose_from_spec


def _rotated(track: HandTrack, rotation: np.ndarray, centre: np.ndarray, wrist: np.ndarray) -> HandTrack:
    """The track's hands turned by ``rotation [F, 3, 3]`` about ``centre [3]``: the skin turns
    about the rest wrist ``J0``, x' = R (x - J0) + J0 + t, so R <- Q R and
    t <- Q (J0 + t - c) + c - J0."""
    pose = track.pose.copy()
    root = axis_angle_to_matrix(torch.as_tensor(pose[:, :3]))
    pose[:, :3] = matrix_to_axis_angle(torch.as_tensor(rotation) @ root).numpy()
    trans = np.einsum("fij,fj->fi", rotation, wrist + track.trans - centre) + centre - wrist
    return HandTrack(pose, track.shape.copy(), trans, track.present.copy(), track.hand)


def pressed_hands(frames: int = 30, press_mm: float = 6.0, twist_deg: float = 12.0, curl: float = 1.0,
                  facing: str = "palms", seed: int = 0, fps: float = 30.0) -> TwoHandSequence:
    """A right and a left hand on either side of z = 0, fingers along +x, their ``facing``
    sides ("palms": the thumbs and fingertips meet; "backs": the backs of the hands, a broad
    contact) towards each other: they approach from 15 mm apart, press ``press_mm`` into each
    other at the middle frame and part. The left hand is the right one's mirror image,
    twisted by ``twist_deg`` about z and with its fingers jittered from frame to frame, so the
    two are not symmetric. ``curl`` scales the relaxed pose."""
    right = HandModel.builtin("right")
    generator = np.random.default_rng(seed)
    relaxed = pose_from_spec(load_preset("poses", "relaxed"), right, "relaxed")[0].double().numpy()
    phase = np.sin(np.linspace(0, np.pi, frames))                        # 0 -> 1 -> 0
    pose = np.tile(relaxed * curl, (frames, 1))
    pose[:, 3:] *= 1.0 + 0.15 * np.sin(np.linspace(0, 2 * np.pi, frames))[:, None]
    turn = {"palms": -np.pi / 2, "backs": np.pi / 2}[facing]               # palm (-y) turned to face +z or -z
    pose[:, :3] = [turn, 0.0, 0.0]
    shape = np.tile(right.default_shape()[0].double().numpy(), (frames, 1))
    with torch.no_grad():
        skin = right.skin(torch.as_tensor(pose, dtype=right.dtype), right.default_shape())
    facing = skin.vertices[..., 2].amax(1).double().numpy()              # [F] the hand's nearest point to z = 0
    half_gap = 0.001 * (7.5 - (7.5 + press_mm / 2) * phase)
    trans = np.zeros((frames, 3))
    trans[:, 2] = -half_gap - facing
    present = np.ones(frames, dtype=bool)
    one = TwoHandSequence(fps, {"right": HandTrack(pose, shape, trans, present)}, "test: pressed hands")
    left = mirrored(one).tracks["left"]
    left.pose[:, 3:] += generator.normal(0, 0.03, (frames, POSE_DIM - 3))
    angle = np.radians(twist_deg) * np.ones(frames)
    c, s = np.cos(angle), np.sin(angle)
    twist = np.zeros((frames, 3, 3))
    twist[:, 0, 0], twist[:, 0, 1], twist[:, 1, 0], twist[:, 1, 1], twist[:, 2, 2] = c, -s, s, c, 1.0
    centre = skin.vertices[frames // 2].mean(0).double().numpy() * np.array([1.0, 1.0, 0.0])
    wrist = right.mirrored().rest_joints[0].double().numpy()
    return TwoHandSequence(fps, {"right": one.tracks["right"], "left": _rotated(left, twist, centre, wrist)},
                           "test: pressed hands")


def write_interhand_joints(clip: TwoHandSequence, hand_for, annotations, capture: str = "0") -> None:
    """The clip's 42 joints a frame as ``val/InterHand2.6M_val_joint_3d.json`` (millimetres,
    InterHand's joint order), as capture ``capture``."""
    import json
    from pathlib import Path

    from cgen_tool.synth.interhand import HAND_OFFSET, INTERHAND_TO_MANO

    keypoints = {}
    for side, track in clip.tracks.items():
        hand = hand_for(side)
        t = lambda a: torch.as_tensor(a, dtype=hand.dtype)  # noqa: E731
        with torch.no_grad():
            keypoints[side] = hand.skin(t(track.pose), t(track.shape), t(track.trans)).keypoints.double().numpy()
    order = np.array(INTERHAND_TO_MANO)
    frames = {}
    for f in range(clip.frames):
        world = np.zeros((42, 3))
        for side, offset in HAND_OFFSET.items():
            world[offset + order] = keypoints[side][f] * 1000.0
        frames[str(f)] = {"world_coord": world.round(3).tolist(), "joint_valid": [[1]] * 42,
                          "hand_type": "interacting", "hand_type_valid": 1}
    folder = Path(annotations) / "val"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "InterHand2.6M_val_joint_3d.json").write_text(json.dumps({capture: frames}))
