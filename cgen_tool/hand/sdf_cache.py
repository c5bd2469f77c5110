"""Hand SDF grids kept on disk, so that a command starts in a second instead of rebuilding them.

Building a :class:`~cgen_tool.hand.sdf.PiecewiseHandSDF` casts millions of rays and
takes several seconds (12 s on one busy core), which every ``cgen-tool generate`` used
to pay before its first grasp. The grids depend only on the hand asset, the shape, the
grid settings, the code that builds them and the Open3D that casts the rays, so they are
stored under a key hashed from exactly those, in :func:`~cgen_tool.core.paths.cache_dir`. A cache that
cannot be written or read is skipped, never an error: the grids are then built.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import warnings
import zipfile

import numpy as np
import torch

from cgen_tool.hand import sdf as hand_sdf
from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError, CgenWarning
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.sdf import PiecewiseHandSDF
from cgen_tool.core.paths import cache_dir


def _key(hand: HandModel, shape: torch.Tensor | None, options: dict) -> str:
    digest = hashlib.sha256(inspect.getsource(hand_sdf).encode())
    digest.update(f"open3d=={importlib.metadata.version('open3d')}".encode())
    rest_vertices, rest_joints = hand.rest(shape, 1)
    for array in (rest_vertices, rest_joints, hand.faces, hand.part_labels, hand.weights):
        digest.update(np.ascontiguousarray(array.detach().cpu().numpy()).tobytes())
    digest.update(repr(sorted(options.items())).encode())
    digest.update(str(hand.dtype).encode())
    return digest.hexdigest()[:24]


def cached_hand_sdf(hand: HandModel, shape: torch.Tensor | None = None, **options) -> PiecewiseHandSDF:
    """``PiecewiseHandSDF(hand, shape, **options)``, read from the cache when it is there."""
    path = cache_dir() / f"hand_sdf_{_key(hand, shape, options)}.npz"
    try:
        if not path.exists():
            raise FileNotFoundError(path)
        with np.load(path, allow_pickle=False) as data:
            state = {k: torch.as_tensor(data[k], device=hand.device) for k in data.files if k.startswith("t:")}
            state.update({k: data[k].item() for k in data.files if k.startswith("n:")})
        sdf = PiecewiseHandSDF.__new__(PiecewiseHandSDF)
        sdf.__dict__.update({k[2:]: v for k, v in state.items()}, hand=hand)
        return sdf
    except FileNotFoundError:
        pass
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        warnings.warn(f"{path}: unreadable hand SDF cache file ({exc.__class__.__name__}); building it again",
                      CgenWarning)
    sdf = PiecewiseHandSDF(hand, shape, **options)
    state = {k: v for k, v in vars(sdf).items() if v is not hand}
    if all(isinstance(v, (torch.Tensor, int, float)) for v in state.values()):   # else not storable: skip
        arrays = {(f"t:{k}" if isinstance(v, torch.Tensor) else f"n:{k}"):
                  (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in state.items()}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(path) as handle:
                np.savez(handle, **arrays)
        except (OSError, CgenError) as exc:   # CgenError: the cache folder is not writable
            warnings.warn(f"{path}: cannot cache the hand SDF ({exc}); it is rebuilt in each process", CgenWarning)
    return sdf
