"""Two-hand sequences: what InterHand-style data, the authoring operators and the exporters share.

A sequence is a frame rate, where it came from, and a track per hand: per frame the hand's
pose (48 values, MANO's layout: global axis-angle then 15 joints), shape and translation
(metres), or the hand's absence. Any dataset converts into it with a short script; two file
forms hold the same content:

- ``.json``, for people and small clips::

    {"format": "cgen-tool.sequence", "version": 1, "layout": "mano", "fps": 30.0,
     "source": "InterHand2.6M val capture 0",
     "hands": {"right": {"hand": "builtin",
                         "frames": [{"pose": [...48], "shape": [...], "trans": [x, y, z]}, null, ...]},
               "left": {...}}}

  (``null``: the hand is absent in that frame; a side that is never present is left out);
- ``.npz``, for long captures: per side ``<side>_pose [F, 48]``, ``<side>_shape [F, S]``,
  ``<side>_trans [F, 3]`` and ``<side>_present [F]`` (bool; the other arrays hold zeros where
  it is false), and ``fps``, ``source``, ``format``, ``version`` as 0-d arrays.

Both are written atomically and read back with every value checked (finite, within the
bounds of :mod:`cgen_tool.core.hand_layout`), a problem being one line naming the file.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MAX_ANGLE_RAD, MAX_SHAPE, MAX_TRANSLATION_M, POSE_DIM, mirror_pose
from cgen_tool.core.presets import check_header, finite_numbers, read_json

FORMAT = "cgen-tool.sequence"
VERSION = 1
SIDES = ("right", "left")
MAX_FPS = 1000.0


@dataclass
class HandTrack:
    """One hand over a sequence's frames."""

    pose: np.ndarray       # [F, 48] MANO layout, radians (zeros where absent)
    shape: np.ndarray      # [F, S]
    trans: np.ndarray      # [F, 3] metres
    present: np.ndarray    # [F] bool
    hand: str = "builtin"  # the hand model the parameters are for

    def __post_init__(self) -> None:
        frames = len(self.present)
        if self.pose.shape != (frames, POSE_DIM) or self.trans.shape != (frames, 3) or self.shape.ndim != 2 \
                or len(self.shape) != frames:
            raise ValueError(f"a track of {frames} frames needs pose [{frames}, {POSE_DIM}], shape [{frames}, S] "
                             f"and trans [{frames}, 3]")


@dataclass
class TwoHandSequence:
    """A clip of one or two hands; ``tracks`` maps ``right`` / ``left`` to a :class:`HandTrack`."""

    fps: float
    tracks: dict[str, HandTrack]
    source: str = ""

    @property
    def frames(self) -> int:
        return len(next(iter(self.tracks.values())).present) if self.tracks else 0


def _check(sequence: TwoHandSequence, where: str) -> None:
    if not sequence.tracks:
        raise CgenError(f"{where}: the sequence has no hand")
    if set(sequence.tracks) - set(SIDES):
        raise CgenError(f"{where}: hands are 'right' and 'left', got {sorted(sequence.tracks)}")
    if not (np.isfinite(sequence.fps) and 0 < sequence.fps <= MAX_FPS):
        raise CgenError(f"{where}: fps must be above 0 and at most {MAX_FPS:g}")
    counts = {len(t.present) for t in sequence.tracks.values()}
    if len(counts) != 1 or 0 in counts:
        raise CgenError(f"{where}: every hand needs the same number of frames, at least one")
    for side, track in sequence.tracks.items():
        for name, values, bound in (("pose", track.pose, MAX_ANGLE_RAD), ("shape", track.shape, MAX_SHAPE),
                                    ("trans", track.trans, MAX_TRANSLATION_M)):
            finite_numbers(np.asarray(values)[track.present], f"{where}: {side} {name}", bound=bound)


def write_sequence(path: str | os.PathLike, sequence: TwoHandSequence) -> Path:
    """Write ``.json`` or ``.npz`` (by the suffix) atomically; checks the sequence first."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".json", ".npz"):
        raise CgenError(f"{path}: a sequence is written as .json or .npz, not {suffix or '(no suffix)'!r}")
    _check(sequence, str(path))
    if suffix == ".json":
        hands = {side: {"hand": t.hand, "frames": [
            {"pose": t.pose[k].tolist(), "shape": t.shape[k].tolist(), "trans": t.trans[k].tolist()}
            if t.present[k] else None for k in range(len(t.present))]} for side, t in sequence.tracks.items()}
        document = {"format": FORMAT, "version": VERSION, "layout": "mano", "fps": float(sequence.fps),
                    "source": sequence.source, "hands": hands}
        data = (json.dumps(document, allow_nan=False) + "\n").encode("utf-8")
    else:
        arrays: dict[str, Any] = {"format": np.array(FORMAT), "version": np.array(VERSION),
                                  "fps": np.array(float(sequence.fps)), "source": np.array(sequence.source)}
        for side, t in sequence.tracks.items():
            keep = t.present[:, None]
            arrays.update({f"{side}_pose": np.where(keep, t.pose, 0.0), f"{side}_shape": np.where(keep, t.shape, 0.0),
                           f"{side}_trans": np.where(keep, t.trans, 0.0), f"{side}_present": t.present.astype(bool),
                           f"{side}_hand": np.array(t.hand)})
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        data = buffer.getvalue()
    with atomic_write(path) as handle:
        handle.write(data)
    return path


def _json_track(record: Any, where: str) -> HandTrack:
    if not isinstance(record, dict) or not isinstance(record.get("frames"), list) or not record["frames"]:
        raise CgenError(f"{where}: needs 'frames', a list with an entry (or null) per frame")
    frames = record["frames"]
    present = np.array([f is not None for f in frames])
    if not present.any():
        raise CgenError(f"{where}: the hand is absent in every frame; leave it out")
    widths = {len(f["shape"]) for f in frames if isinstance(f, dict) and isinstance(f.get("shape"), list)}
    width = widths.pop() if len(widths) == 1 else None
    if width is None:
        raise CgenError(f"{where}: every present frame needs a 'shape' list, all of the same length")
    pose, shape, trans = np.zeros((len(frames), POSE_DIM)), np.zeros((len(frames), width)), np.zeros((len(frames), 3))
    for k, frame in enumerate(frames):
        if frame is None:
            continue
        if not isinstance(frame, dict) or not {"pose", "shape", "trans"} <= set(frame):
            raise CgenError(f"{where}: frame {k} needs pose, shape and trans (or null when the hand is absent)")
        pose[k] = finite_numbers(frame["pose"], f"{where}: frame {k}: pose", POSE_DIM, MAX_ANGLE_RAD)
        shape[k] = finite_numbers(frame["shape"], f"{where}: frame {k}: shape", width, MAX_SHAPE)
        trans[k] = finite_numbers(frame["trans"], f"{where}: frame {k}: trans", 3, MAX_TRANSLATION_M)
    hand = record.get("hand", "builtin")
    if not isinstance(hand, str):
        raise CgenError(f"{where}: hand must be a name such as 'builtin' or 'mano'")
    return HandTrack(pose, shape, trans, present, hand)


def read_sequence(path: str | os.PathLike) -> TwoHandSequence:
    """A sequence written by :func:`write_sequence` (or by a converter in its format)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except FileNotFoundError:
            raise CgenError(f"{path}: sequence file not found") from None
        except (OSError, ValueError, EOFError) as exc:
            raise CgenError(f"{path}: not a readable .npz sequence ({exc.__class__.__name__})") from None
        if str(arrays.get("format", "")) != FORMAT:
            raise CgenError(f"{path}: not a cgen-tool sequence file")
        tracks = {}
        for side in SIDES:
            if f"{side}_present" in arrays:
                try:
                    tracks[side] = HandTrack(*(np.asarray(arrays[f"{side}_{k}"], np.float64)
                                               for k in ("pose", "shape", "trans")),
                                             np.asarray(arrays[f"{side}_present"], bool),
                                             str(arrays.get(f"{side}_hand", "builtin")))
                except (KeyError, ValueError) as exc:
                    raise CgenError(f"{path}: {side} hand: {exc}") from None
        sequence = TwoHandSequence(float(arrays.get("fps", np.nan)), tracks, str(arrays.get("source", "")))
    else:
        document = read_json(path, "sequence")
        check_header(document, str(path), FORMAT, VERSION, "sequence")
        hands = document.get("hands")
        if not isinstance(hands, dict):
            raise CgenError(f"{path}: 'hands' must map right and left to their frames")
        fps = document.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)):
            raise CgenError(f"{path}: fps must be a number")
        tracks = {side: _json_track(record, f"{path}: {side} hand") for side, record in hands.items()}
        sequence = TwoHandSequence(float(fps), tracks, str(document.get("source", "")))
    _check(sequence, str(path))
    return sequence


def trimmed(sequence: TwoHandSequence, start: int, stop: int | None = None) -> TwoHandSequence:
    """Frames ``start`` to ``stop`` (exclusive, Python's slice rules); a hand absent in all of
    them is left out. Raises :class:`CgenError` for a range with no frame or no hand."""
    frames = range(sequence.frames)[start:stop]
    if not frames:
        raise CgenError(f"frames {start}:{stop} select none of the sequence's {sequence.frames}")
    part = slice(frames.start, frames.stop, frames.step)
    tracks = {side: HandTrack(t.pose[part], t.shape[part], t.trans[part], t.present[part], t.hand)
              for side, t in sequence.tracks.items() if t.present[part].any()}
    if not tracks:
        raise CgenError(f"frames {start}:{stop}: no hand is present in them")
    return TwoHandSequence(sequence.fps, tracks, sequence.source)


def retimed(sequence: TwoHandSequence, fps: float) -> TwoHandSequence:
    """The sequence resampled at ``fps`` over the same duration (the last frame kept where the
    new rate lands on it): at each new time each hand's joint rotations are slerped and its
    translation and shape interpolated between the two frames around it. A hand is present
    at a new frame where both of those frames have it (on an old frame exactly: where it has)."""
    import torch

    from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_axis_angle, slerp

    if not (np.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise CgenError(f"fps {fps}: must be above 0 and at most {MAX_FPS:g}")
    n = sequence.frames
    count = int(np.floor((n - 1) * fps / sequence.fps + 1e-9)) + 1
    times = np.arange(count) * (sequence.fps / fps)                 # [count] in old frames
    lo = np.minimum(np.floor(times + 1e-9).astype(int), n - 1)
    hi = np.minimum(lo + 1, n - 1)
    w = np.clip(times - lo, 0.0, 1.0)
    on_frame = w < 1e-9
    tracks = {}
    for side, t in sequence.tracks.items():
        matrices = axis_angle_to_matrix(torch.as_tensor(t.pose.reshape(n, -1, 3), dtype=torch.float64))
        q = matrix_to_quaternion(matrices).numpy()                      # [n, 16, 4]
        between = slerp(q[lo], q[hi], w[:, None, None])
        pose = quaternion_to_axis_angle(torch.as_tensor(between)).numpy().reshape(count, -1)
        present = np.where(on_frame, t.present[lo], t.present[lo] & t.present[hi])
        lerp = lambda a: (1.0 - w[:, None]) * a[lo] + w[:, None] * a[hi]  # noqa: E731
        pose, trans, shape = (np.where(present[:, None], v, 0.0) for v in (pose, lerp(t.trans), lerp(t.shape)))
        if present.any():
            tracks[side] = HandTrack(pose, shape, trans, present, t.hand)
    if not tracks:
        raise CgenError(f"fps {fps:g}: no hand is present at any of the new frames")
    return TwoHandSequence(float(fps), tracks, sequence.source)


def mirrored(sequence: TwoHandSequence) -> TwoHandSequence:
    """The sequence reflected through the z = 0 plane: each right hand becomes a left one and
    the other way round. The left hand model is the right one reflected in z
    (:mod:`cgen_tool.core.hand_layout`), so its root ``M (J + trans) = M J + M trans``: the
    translation reflects as the joints do, and the pose by :func:`mirror_pose`."""
    reflect = np.array([1.0, 1.0, -1.0])
    other = {"right": "left", "left": "right"}
    return TwoHandSequence(sequence.fps, {
        other[side]: HandTrack(mirror_pose(t.pose), t.shape.copy(), t.trans * reflect, t.present.copy(), t.hand)
        for side, t in sequence.tracks.items()}, sequence.source)
