"""InterHand2.6M's 3D joints as a two-hand sequence, without MANO (``cgen-tool interhand-import``).

The v1.0 release's ``annotations/<split>/InterHand2.6M_<split>_joint_3d.json`` maps a capture
id and a frame index to ``world_coord`` (42 joints, millimetres, world frame), ``joint_valid``
and ``hand_type`` (formats: ``shared/formats/interhand.md``). Joints 0-20 are the right hand
and 21-41 the left, each thumb tip to thumb base, then index, middle, ring and pinky tip to
base, then the wrist: :data:`INTERHAND_TO_MANO` maps them onto MANO's 21-keypoint order. Each
hand present in a frame (its wrist and at least :data:`MIN_VALID_JOINTS` joints valid) is
fitted with the built-in hand (:func:`cgen_tool.hand.fit.fit_keypoints`: the subject's shape
from the bone lengths, then every frame), giving a :class:`~cgen_tool.core.sequence.TwoHandSequence`
at the release's 30 frames a second, in metres, in the world frame or a chosen camera's.

The joint file is streamed: one capture is built, whatever the file's size. Nothing of the
dataset is shipped; the tests write small files in its layout.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cgen_tool.core.errors import CgenError
from cgen_tool.core.presets import read_json
from cgen_tool.core.sequence import HandTrack, TwoHandSequence
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.mano import TRANS_MISREAD_ABOVE_M

# MANO keypoint k (16 joints, then the thumb, index, middle, ring, pinky tips) <- InterHand joint.
INTERHAND_TO_MANO = (20, 7, 6, 5, 11, 10, 9, 19, 18, 17, 15, 14, 13, 3, 2, 1, 0, 4, 8, 12, 16)
HAND_OFFSET = {"right": 0, "left": 21}
MIN_VALID_JOINTS = 15
RELEASE_FPS = 30.0
MM_TO_M = 1e-3
# A hand spans about 180 mm: coordinates all within this many units are metres read as millimetres.
METRES_MISREAD_BELOW = 5.0



def _file(annot_dir: Path, split: str, kind: str) -> Path:
    path = Path(annot_dir) / split / f"InterHand2.6M_{split}_{kind}.json"
    if not path.exists():
        raise CgenError(f"{path}: not found (expected annotations/{split}/InterHand2.6M_{split}_{kind}.json)")
    return path


def _capture(path: Path, capture: str) -> object:
    """One capture's object of a split's JSON file, built alone: the file is streamed
    (ijson), so a train split of a few hundred MB costs the memory of one capture."""
    import ijson

    try:
        with open(path, "rb") as handle:
            for value in ijson.items(handle, capture, use_float=True):
                return value
    except ijson.JSONError as exc:
        raise CgenError(f"{path}: not valid JSON ({' '.join(str(exc).split())[:80]})") from None
    except OSError as exc:
        raise CgenError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    raise CgenError(f"{path}: no capture {capture}")


def _frames(path: Path, capture: str, frames: tuple[int | None, int | None], what: str) -> tuple[dict, list[int]]:
    """One capture's records of a split's file and its frame indices ``start <= index < stop``, sorted."""
    records = _capture(path, str(capture))
    if not isinstance(records, dict):
        raise CgenError(f"{path}: capture {capture} must map frame indices to {what}")
    start, stop = frames
    chosen = sorted(int(k) for k in records if str(k).lstrip("-").isdigit()
                    and (start is None or int(k) >= start) and (stop is None or int(k) < stop))
    if not chosen:
        raise CgenError(f"{path}: capture {capture} has no frame in {start}:{stop}")
    return records, chosen


def read_joints(annot_dir: Path, split: str, capture: str, frames: tuple[int | None, int | None] = (None, None)
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frame indices [F], world coordinates [F, 42, 3] metres, valid [F, 42])`` of one
    capture, for frame indices ``start <= index < stop``."""
    path = _file(annot_dir, split, "joint_3d")
    records, chosen = _frames(path, capture, frames, "joints")
    coordinates = np.zeros((len(chosen), 42, 3))
    valid = np.zeros((len(chosen), 42), bool)
    for row, index in enumerate(chosen):
        record = records[str(index)]
        try:
            coordinates[row] = np.asarray(record["world_coord"], np.float64).reshape(42, 3)
            valid[row] = np.asarray(record["joint_valid"], np.float64).reshape(42) > 0
        except (KeyError, TypeError, ValueError):
            raise CgenError(f"{path}: capture {capture} frame {index}: needs world_coord (42 x 3) and "
                            "joint_valid (42)") from None
    valid &= np.isfinite(coordinates).all(-1)
    if valid.any() and np.abs(coordinates[valid]).max() < METRES_MISREAD_BELOW:
        raise CgenError(f"{path}: the joints all lie within {METRES_MISREAD_BELOW:g} units of the origin: they "
                        "look like metres, but joint_3d.json holds millimetres")
    return np.array(chosen), coordinates * MM_TO_M, valid


def camera_pose(annot_dir: Path, split: str, capture: str, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation [3, 3], position [3] metres)`` of camera ``camera``: world -> camera is
    ``X_cam = rotation (X - position)``."""
    path = _file(annot_dir, split, "camera")
    cameras = read_json(path, "InterHand camera").get(str(capture))
    try:
        rotation = np.asarray(cameras["camrot"][str(camera)], np.float64).reshape(3, 3)
        position = np.asarray(cameras["campos"][str(camera)], np.float64).reshape(3) * MM_TO_M
    except (KeyError, TypeError, ValueError):
        raise CgenError(f"{path}: no camera {camera} for capture {capture}") from None
    if not (np.isfinite(rotation).all() and np.isfinite(position).all()):
        raise CgenError(f"{path}: camera {camera} of capture {capture} holds NaN or infinite values")
    return rotation, position


def to_camera(annot_dir: Path, split: str, capture: str, camera: str, points: np.ndarray) -> np.ndarray:
    """World points ``[..., 3]`` (metres) in camera ``camera``'s frame: ``R (X - campos)``."""
    rotation, position = camera_pose(annot_dir, split, capture, camera)
    return (points - position) @ rotation.T


def import_interhand(annot_dir: Path, split: str, capture: str, hand_for: Callable[[str], HandModel],
                     frames: tuple[int | None, int | None] = (None, None), camera: str | None = None,
                     log: Callable[[str], None] = lambda _: None) -> TwoHandSequence:
    """One capture's hands as a sequence, each fitted to its joints (see the module notes)."""
    from cgen_tool.hand.fit import fit_keypoints

    indices, world, valid = read_joints(annot_dir, split, capture, frames)
    if camera is not None:
        world = to_camera(annot_dir, split, capture, camera, world)
    order = np.array(INTERHAND_TO_MANO)
    tracks = {}
    for side, offset in HAND_OFFSET.items():
        keypoints, seen = world[:, offset + order], valid[:, offset + order]
        present = seen[:, 0] & (seen.sum(1) >= MIN_VALID_JOINTS)
        if not present.any():
            continue
        hand = hand_for(side)
        fit = fit_keypoints(hand, keypoints[present], seen[present])
        pose, trans = np.zeros((len(indices), 48)), np.zeros((len(indices), 3))
        pose[present], trans[present] = fit.pose, fit.trans
        shape = np.zeros((len(indices), len(fit.shape)))
        shape[present] = fit.shape
        tracks[side] = HandTrack(pose, shape, trans, present)
        log(f"{side} hand: {int(present.sum())} of {len(indices)} frames, mean joint error "
            f"{fit.error_m.mean() * 1000:.1f} mm")
    if not tracks:
        raise CgenError(f"capture {capture}: no frame has a hand with its wrist and {MIN_VALID_JOINTS} joints valid")
    frame_of = f"frames {indices[0]}-{indices[-1]}"
    return TwoHandSequence(RELEASE_FPS, tracks, f"InterHand2.6M {split} capture {capture} {frame_of}"
                           + (f" camera {camera}" if camera is not None else ""))


def read_mano_fits(annot_dir: Path, split: str, capture: str, frames: tuple[int | None, int | None] = (None, None)
                   ) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]]:
    """``(frame indices [F], {side: (pose [F, 48], shape [F, 10], trans [F, 3], present [F])})``
    of one capture's ``MANO_NeuralAnnot.json``: MANO's own layer values, a ``null`` hand absent."""
    path = _file(annot_dir, split, "MANO_NeuralAnnot")
    records, chosen = _frames(path, capture, frames, "MANO fits")
    out = {}
    for side in HAND_OFFSET:
        pose, shape, trans = np.zeros((len(chosen), 48)), np.zeros((len(chosen), 10)), np.zeros((len(chosen), 3))
        present = np.zeros(len(chosen), bool)
        for row, index in enumerate(chosen):
            record = records[str(index)]
            fit = record.get(side) if isinstance(record, dict) else None
            if fit is None:
                continue
            try:
                pose[row], shape[row], trans[row] = (np.asarray(fit[key], np.float64).reshape(size)
                                                     for key, size in (("pose", 48), ("shape", 10), ("trans", 3)))
            except (KeyError, TypeError, ValueError):
                raise CgenError(f"{path}: capture {capture} frame {index} {side}: needs pose (48 values), shape (10) "
                                "and trans (3), or null") from None
            if not all(np.isfinite(a[row]).all() for a in (pose, shape, trans)):
                raise CgenError(f"{path}: capture {capture} frame {index} {side}: NaN or infinite values")
            present[row] = True
        if present.any():
            if np.median(np.abs(trans[present])) > TRANS_MISREAD_ABOVE_M:
                raise CgenError(f"{path}: the {side} hand's trans lies {np.median(np.abs(trans[present])):.0f} units "
                                "from the origin: it looks like millimetres, but NeuralAnnot's trans is in metres")
            out[side] = (pose, shape, trans, present)
    return np.array(chosen), out


def import_interhand_mano(annot_dir: Path, split: str, capture: str, hand_for: Callable[[str], HandModel],
                          mano_dir: Path, frames: tuple[int | None, int | None] = (None, None),
                          camera: str | None = None, log: Callable[[str], None] = lambda _: None) -> TwoHandSequence:
    """One capture's NeuralAnnot MANO fits applied exactly with the user's MANO (``hand_for``
    gives its models; ``mano_dir`` their files, for ``hands_mean``): see
    :func:`~cgen_tool.hand.mano.from_mano_layer`. World frame, or camera ``camera``'s: there
    the root's rotation is turned and its joint moved as every vertex is, ``R (X - campos)``."""
    import torch

    from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle
    from cgen_tool.hand.mano import from_mano_layer, read_hands_mean

    indices, fits = read_mano_fits(annot_dir, split, capture, frames)
    if not fits:
        raise CgenError(f"capture {capture}: every hand is null in the MANO fits of frames {indices[0]}-{indices[-1]}")
    view = camera_pose(annot_dir, split, capture, camera) if camera is not None else None
    tracks = {}
    for side, (mano_pose, shape, mano_trans, present) in fits.items():
        hand = hand_for(side)
        pose, trans = np.zeros_like(mano_pose), np.zeros_like(mano_trans)
        pose[present], trans[present] = from_mano_layer(hand, mano_pose[present], shape[present], mano_trans[present],
                                                        read_hands_mean(mano_dir, side))
        if view is not None:
            rotation, position = view
            with torch.no_grad():
                root = hand.rest(torch.as_tensor(shape, dtype=hand.dtype), len(shape))[1][:, 0].double().numpy()
            turned = torch.as_tensor(rotation) @ axis_angle_to_matrix(torch.as_tensor(pose[:, :3]))
            pose[:, :3] = matrix_to_axis_angle(turned).numpy()
            trans = (root + trans - position) @ rotation.T - root
        tracks[side] = HandTrack(np.where(present[:, None], pose, 0.0), np.where(present[:, None], shape, 0.0),
                                 np.where(present[:, None], trans, 0.0), present, hand.asset.name)
        log(f"{side} hand: {int(present.sum())} of {len(indices)} frames (MANO fits)")
    return TwoHandSequence(RELEASE_FPS, tracks, f"InterHand2.6M {split} capture {capture} frames "
                           f"{indices[0]}-{indices[-1]}, MANO fits" + (f" camera {camera}" if camera else ""))
