"""ARCTIC's MANO fits as a two-hand sequence (``cgen-tool arctic-import``), with the user's MANO.

A sequence's ``raw_seqs/sNN/<sequence>.mano.npy`` is a pickled dict, per hand (``right``,
``left``): ``rot [T, 3]`` (the root's axis-angle), ``pose [T, 45]`` (finger values, offsets
from MANO's ``hands_mean``: ``flat_hand_mean=False``), ``trans [T, 3]`` and ``shape [T, 10]``,
in metres in the world frame (formats: ``shared/formats/interhand.md``). The file is read
with a restricted unpickler (:func:`~cgen_tool.core.safe_pickle.read_npy`), so it can run no
code, and the values are applied as :func:`~cgen_tool.hand.mano.from_mano_layer` says. A frame
whose values are not finite leaves that hand absent there.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cgen_tool.core.errors import CgenError, one_line
from cgen_tool.core.safe_pickle import RefusedGlobal, read_npy
from cgen_tool.core.sequence import HandTrack, TwoHandSequence
from cgen_tool.hand.mano import TRANS_MISREAD_ABOVE_M
from cgen_tool.hand.model import HandModel

SIDES = ("right", "left")
FIELDS = {"rot": 3, "pose": 45, "trans": 3, "shape": 10}


def read_arctic(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{side: {rot, pose, trans, shape}}`` float64 arrays of one ``.mano.npy``, checked."""
    try:
        with open(path, "rb") as handle:
            data = read_npy(handle)
    except RefusedGlobal as exc:
        raise CgenError(f"{path}: refusing to unpickle {exc}: an ARCTIC .mano.npy holds only numpy data") from None
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the file ({exc.strerror or one_line(exc)})") from None
    except Exception as exc:  # not an .npy, truncated, a broken pickle
        raise CgenError(f"{path}: not a readable .npy file ({one_line(exc)})") from None
    data = data.item() if data.ndim == 0 else None
    if not isinstance(data, dict) or not any(side in data for side in SIDES):
        raise CgenError(f"{path}: expected a dict with 'right' and/or 'left' MANO parameters (an ARCTIC .mano.npy)")
    out = {}
    for side in (s for s in SIDES if s in data):
        hand = data[side]
        if not isinstance(hand, dict):
            raise CgenError(f"{path}: {side} must hold rot, pose, trans and shape")
        arrays = {}
        for name, width in FIELDS.items():
            try:
                arrays[name] = np.asarray(hand[name], np.float64).reshape(-1, width)
            except KeyError:
                raise CgenError(f"{path}: {side} has no {name}") from None
            except (TypeError, ValueError):
                raise CgenError(f"{path}: {side} {name} must be numbers, {width} a frame") from None
        if len({len(a) for a in arrays.values()}) != 1 or not len(arrays["rot"]):
            raise CgenError(f"{path}: {side}: rot, pose, trans and shape need the same number of frames, at least one")
        finite = np.isfinite(arrays["trans"]).all(1)
        if finite.any() and np.median(np.abs(arrays["trans"][finite])) > TRANS_MISREAD_ABOVE_M:
            raise CgenError(f"{path}: the {side} hand's trans lies far from the origin: it looks like millimetres, "
                            "but ARCTIC's trans is in metres")
        out[side] = arrays
    if len({len(a["rot"]) for a in out.values()}) != 1:
        raise CgenError(f"{path}: the hands have different numbers of frames")
    return out


def import_arctic(path: Path, hand_for: Callable[[str], HandModel], mano_dir: Path, fps: float,
                  log: Callable[[str], None] = lambda _: None) -> TwoHandSequence:
    """One ARCTIC sequence's hands, as MANO posed them (``hand_for`` gives the user's MANO models)."""
    from cgen_tool.hand.mano import from_mano_layer, read_hands_mean

    tracks = {}
    for side, a in read_arctic(Path(path)).items():
        frames = len(a["rot"])
        present = np.all([np.isfinite(v).all(1) for v in a.values()], axis=0)
        pose, trans = np.zeros((frames, 48)), np.zeros((frames, 3))
        shape = np.where(present[:, None], a["shape"], 0.0)
        if present.any():
            mano_pose = np.concatenate([a["rot"], a["pose"]], 1)[present]
            pose[present], trans[present] = from_mano_layer(hand_for(side), mano_pose, shape[present],
                                                            a["trans"][present], read_hands_mean(mano_dir, side))
            tracks[side] = HandTrack(pose, shape, trans, present, hand_for(side).asset.name)
        log(f"{side} hand: {int(present.sum())} of {frames} frames")
    if not tracks:
        raise CgenError(f"{path}: no frame has a hand with finite values")
    return TwoHandSequence(float(fps), tracks, f"ARCTIC {Path(path).name}")
