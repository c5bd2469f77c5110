"""Training the ContactGen CVAE on a maps cache, checkpoints that resume, and model files.

Maps cache
    One ``.npz`` file, or a folder of ``.npz`` shards (read in name order and
    concatenated), holding M examples of N object points each:

    ============  ===========  ===========================================================
    points        [M, N, 3]    float32, object points in metres (object centred)
    normals       [M, N, 3]    float32, unit outward normals
    contact       [M, N]       float16/float32 in [0, 1]
    part          [M, N]       int8, 0..15 (0..31 for two hands: the right hand's parts, then the left's)
    direction     [M, N, 3]    float16, unit vectors in the part frames
    object_id     [M]          str or int, which object the example is on
    split         [M]          str, "train" or "val"
    n_parts       []           int, optional: 16 (one hand, the default) or 32 (two hands)
    ============  ===========  ===========================================================

Augmentation
    Each training example is rotated by a random rotation, ``R = Rz(c) Ry(b) Rx(a)``
    with each angle uniform in ±30° (paper, Sec. 6). Only the points and normals are
    rotated. The maps stay as they are, because an example is a whole scene (object
    and hand) and rotating the scene changes none of them: contact and part depend on
    distances only, and the direction ``D = R_b^T (o - p_b) / |o - p_b|`` lives in the
    part's frame, so under a scene rotation Q (``o -> Q o``, ``p_b -> Q p_b``,
    ``R_b -> Q R_b``) it becomes ``R_b^T Q^T Q (o - p_b) / |...| = D``. Rotating the
    directions too would break the pairing between the maps and the hand that made them.

Training loop (:func:`train`)
    Adam; the KL weight rises linearly from 0 to ``lambda_kl`` over
    ``kl_warmup_epochs`` epochs (counted in optimiser steps); a validation loss on the
    "val" split after every epoch (no augmentation, fixed noise, full KL weight, so the
    numbers compare across epochs); ``last.pt`` written atomically after every epoch and
    ``best.pt`` whenever the validation loss improves. A later call with ``resume=True``
    continues from ``last.pt``. Every epoch's shuffling, augmentation and latent noise
    come from a generator seeded by ``(seed, epoch)``, so a run stopped after epoch k and
    resumed gives the same weights as one that never stopped.

Speed on 2 CPU cores (default :class:`~cgen_tool.learn.cvae.CVAEConfig`, batch 16 x 2048
points, forward + backward + Adam step): 0.52-0.62 s on a quiet machine, so an epoch of
20,000 examples (1,250 steps) takes 11-13 minutes plus about half a minute of
validation. ``n_points=1024`` (``--points 1024``) trains on a random half of each
example's points at about 0.43 s per step (not twice as fast: the 512 centroid groups
of the first SA layer cost the same). One thread: about 0.8 s per step. Other processes
on the same cores can slow two OpenMP threads down several-fold (each waits for the
other); ``threads=1`` (``--threads 1``) is the steadier choice on a shared machine.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.learn.cvae import CODES, ContactGenCVAE, CVAEConfig, LatentBank, N_PARTS, parameter_count, two_hand_model
from cgen_tool.core.errors import CgenError, one_line

KEYS = ("points", "normals", "contact", "part", "direction", "object_id", "split")
SPLITS = ("train", "val")
MAX_ANGLE = math.pi / 6                      # ±30° per axis (paper)
CHECKPOINT_FORMAT = "cgen-tool/cvae-checkpoint"
MODEL_FORMAT = "cgen-tool/cvae-model"
FORMAT_VERSION = 1
PRESETS = {"cpu": CVAEConfig, "paper": CVAEConfig.paper, "tiny": CVAEConfig.tiny}
LOSS_TERMS = ("total", "rec", "contact", "part", "direction", "kl")


# --------------------------------------------------------------------------- maps cache


@dataclass
class MapsCache:
    """Contact maps for training, in memory (see the module docstring for the layout)."""

    points: np.ndarray
    normals: np.ndarray
    contact: np.ndarray
    part: np.ndarray
    direction: np.ndarray
    object_id: np.ndarray
    split: np.ndarray
    source: str = ""
    n_parts: int = N_PARTS      # part labels: 16 for one hand, 32 for a pair

    def __post_init__(self) -> None:
        where = self.source or "maps cache"
        m, n = self.points.shape[:2] if self.points.ndim == 3 else (None, None)
        expect = {"points": (m, n, 3), "normals": (m, n, 3), "contact": (m, n), "part": (m, n),
                  "direction": (m, n, 3), "object_id": (m,), "split": (m,)}
        for key, shape in expect.items():
            got = getattr(self, key).shape
            if m is None or got != shape:
                raise CgenError(f"{where}: {key} has shape {list(got)}, expected {list(shape)} "
                                f"(points must be [M, N, 3])")
        if m == 0:
            raise CgenError(f"{where}: holds no examples")
        bad_split = set(np.unique(self.split).tolist()) - set(SPLITS)
        if bad_split:
            raise CgenError(f"{where}: split values must be 'train' or 'val', found {sorted(bad_split)}")
        if self.part.min() < 0 or self.part.max() >= self.n_parts:
            raise CgenError(f"{where}: part labels must be 0..{self.n_parts - 1}, found "
                            f"{self.part.min()}..{self.part.max()}")
        for key in ("points", "normals", "contact", "direction"):
            if not np.isfinite(getattr(self, key)).all():
                raise CgenError(f"{where}: {key} holds NaN or infinite values")

    def __len__(self) -> int:
        return self.points.shape[0]

    @property
    def n_points(self) -> int:
        return self.points.shape[1]

    def indices(self, split: str) -> np.ndarray:
        """Example indices of one split, ascending."""
        return np.flatnonzero(self.split == split)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MapsCache":
        """Read an ``.npz`` file or a folder of ``.npz`` shards; one-line :class:`CgenError` on bad input."""
        path = Path(path)
        if path.is_dir():
            shards = sorted(path.glob("*.npz"))
            if not shards:
                raise CgenError(f"{path}: no .npz shards in this folder")
        elif path.is_file():
            shards = [path]
        else:
            raise CgenError(f"{path}: maps cache not found")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in KEYS}
        labels = set()
        for shard in shards:
            try:
                with np.load(shard, allow_pickle=False) as data:
                    missing = [k for k in KEYS if k not in data.files]
                    if missing:
                        raise CgenError(f"{shard}: not a maps cache, missing {', '.join(missing)}")
                    for k in KEYS:
                        parts[k].append(data[k])
                    labels.add(int(data["n_parts"]) if "n_parts" in data.files else N_PARTS)
            except CgenError:
                raise
            except Exception as exc:  # zip/pickle/format errors: all mean "not readable"
                raise CgenError(f"{shard}: unreadable maps cache ({one_line(exc)})") from exc
        try:
            arrays = {k: np.concatenate(v) for k, v in parts.items()}
        except ValueError as exc:
            raise CgenError(f"{path}: shards do not fit together ({one_line(exc)})") from exc
        arrays["split"] = arrays["split"].astype(str)
        if len(labels) > 1:
            raise CgenError(f"{path}: shards of one-hand and two-hand maps do not mix (part labels {sorted(labels)})")
        return cls(**arrays, source=str(path), n_parts=labels.pop())

    def save(self, path: str | os.PathLike) -> Path:
        """Write as one compressed ``.npz`` (atomically), with the standard dtypes."""
        path = Path(path)
        arrays = {"points": self.points.astype(np.float32), "normals": self.normals.astype(np.float32),
                  "contact": self.contact.astype(np.float16), "part": self.part.astype(np.int8),
                  "direction": self.direction.astype(np.float16), "object_id": np.asarray(self.object_id),
                  "split": self.split.astype(str)}
        if self.n_parts != N_PARTS:
            arrays["n_parts"] = np.array(self.n_parts)
        with atomic_write(path) as handle:
            np.savez_compressed(handle, **arrays)
        return path


def synthetic_cache(n_examples: int = 64, n_points: int = 256, seed: int = 0, val_fraction: float = 0.25,
                    grasps_per_object: int = 4) -> MapsCache:
    """A small, structured stand-in for real maps, for tests and smoke runs of ``train``.

    Objects are spheres or boxes (3 to 6 cm); each is touched ``grasps_per_object``
    times, from the sides u = +x, -x, +z, -z in turn, so the side is a hidden factor the
    CVAE has to carry in its contact code. Contact rises from 0 to 1 as the point's
    direction from the centre turns towards u; touched points get one of 15 finger parts
    by their angle around u, the rest the palm (0); the direction is the point's offset
    from a pivot 10 cm out along u, in a frame that turns with u. The last
    ``val_fraction`` of the objects form the "val" split.
    """
    rng = np.random.default_rng(seed)
    sides = np.array([[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    object_id = np.arange(n_examples) // grasps_per_object
    n_objects = int(object_id[-1]) + 1
    obj_pts = np.empty((n_objects, n_points, 3))
    obj_nrm = np.empty((n_objects, n_points, 3))
    for i in range(n_objects):
        if i % 2 == 0:                               # sphere
            v = rng.normal(size=(n_points, 3))
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            obj_pts[i], obj_nrm[i] = rng.uniform(0.03, 0.06) * v, v
        else:                                        # box, faces picked by area
            half = rng.uniform(0.015, 0.03, size=3)
            areas = np.repeat([half[1] * half[2], half[0] * half[2], half[0] * half[1]], 2)
            face = rng.choice(6, size=n_points, p=areas / areas.sum())
            axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
            q = rng.uniform(-1, 1, size=(n_points, 3)) * half
            q[np.arange(n_points), axis] = sign * half[axis]
            n = np.zeros((n_points, 3))
            n[np.arange(n_points), axis] = sign
            obj_pts[i], obj_nrm[i] = q, n
    pts, nrm = obj_pts[object_id], obj_nrm[object_id]
    u = sides[np.arange(n_examples) % grasps_per_object % 4]             # [M, 3]
    e1 = np.where(np.abs(u[:, :1]) > 0.5, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    e2 = np.cross(u, e1)
    frame = np.stack([e1, e2, u], axis=1)                                # rows: hand frame axes
    unit = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    facing = np.einsum("mnk,mk->mn", unit, u)
    contact = np.clip((facing - 0.4) / 0.5, 0.0, 1.0)
    local = np.einsum("mjk,mnk->mnj", frame, pts)                         # point in the hand frame
    angle = np.arctan2(local[..., 1], local[..., 0])
    part = np.where(contact > 0.05, 1 + np.minimum((angle + np.pi) / (2 * np.pi) * 15, 14).astype(int), 0)
    offset = local - np.array([0.0, 0.0, 0.10])
    direction = offset / np.linalg.norm(offset, axis=-1, keepdims=True)
    split = np.where(object_id >= round(n_objects * (1 - val_fraction)), "val", "train")
    return MapsCache(points=pts.astype(np.float32), normals=nrm.astype(np.float32),
                     contact=contact.astype(np.float16), part=part.astype(np.int8),
                     direction=direction.astype(np.float16), object_id=object_id, split=split,
                     source="synthetic")


# --------------------------------------------------------------------------- dataset


def random_rotations(n: int, max_angle: float = MAX_ANGLE, generator: torch.Generator | None = None) -> torch.Tensor:
    """``[n, 3, 3]`` rotations ``Rz(c) Ry(b) Rx(a)``, each angle uniform in ``[-max_angle, max_angle]``."""
    a, b, c = ((torch.rand(3, n, generator=generator, dtype=torch.float64) * 2 - 1) * max_angle).unbind(0)
    one, zero = torch.ones_like(a), torch.zeros_like(a)

    def mat(rows):
        return torch.stack([torch.stack(r, -1) for r in rows], -2)

    rx = mat([[one, zero, zero], [zero, a.cos(), -a.sin()], [zero, a.sin(), a.cos()]])
    ry = mat([[b.cos(), zero, b.sin()], [zero, one, zero], [-b.sin(), zero, b.cos()]])
    rz = mat([[c.cos(), -c.sin(), zero], [c.sin(), c.cos(), zero], [zero, zero, one]])
    return (rz @ ry @ rx).float()


@dataclass
class Batch:
    """Model inputs for B examples: ``obj [B, N, 6]``, ``contact [B, N]``, ``part [B, N]``
    int64, ``direction [B, N, 3]`` (all float32 but ``part``)."""

    obj: torch.Tensor
    contact: torch.Tensor
    part: torch.Tensor
    direction: torch.Tensor
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


class MapsDataset(torch.utils.data.Dataset):
    """One split of a :class:`MapsCache` as model inputs, with optional rotation augmentation.

    ``n_points``: use a random subset of that many points per example (fresh every time
    when augmenting; a fixed, seeded subset otherwise). ``__getitem__`` returns a dict
    ``obj [N, 6]``, ``contact [N]``, ``part [N]``, ``direction [N, 3]`` drawing from the
    dataset's own generator; the training loop uses :meth:`batch` with its own.
    """

    def __init__(self, cache: MapsCache, split: str = "train", augment: bool = True,
                 max_angle: float = MAX_ANGLE, n_points: int | None = None, seed: int = 0):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}")
        if n_points is not None and not 0 < n_points <= cache.n_points:
            raise CgenError(f"{cache.source or 'maps cache'}: cannot train on {n_points} of its {cache.n_points} points")
        self.cache, self.split, self.augment, self.max_angle = cache, split, augment, max_angle
        self.n_points = None if n_points == cache.n_points else n_points
        self.rows = cache.indices(split)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        b = self.batch(np.array([i]), self.generator)
        return {"obj": b.obj[0], "contact": b.contact[0], "part": b.part[0], "direction": b.direction[0]}

    def batch(self, positions: np.ndarray | torch.Tensor, generator: torch.Generator | None = None) -> Batch:
        """The examples at ``positions`` (0..len-1 within this split) as one :class:`Batch`."""
        rows = self.rows[np.asarray(positions, dtype=np.int64)]
        c = self.cache
        points = torch.from_numpy(c.points[rows].astype(np.float32, copy=False))
        normals = torch.from_numpy(c.normals[rows].astype(np.float32, copy=False))
        contact = torch.from_numpy(c.contact[rows].astype(np.float32))
        part = torch.from_numpy(c.part[rows].astype(np.int64))
        direction = torch.from_numpy(c.direction[rows].astype(np.float32))
        if self.n_points is not None:
            if self.augment:
                keys = torch.rand(len(rows), c.n_points, generator=generator)
            else:   # the same subset for an example every time
                keys = torch.stack([torch.rand(c.n_points, generator=torch.Generator().manual_seed(self.seed * 7919 + int(r)))
                                    for r in rows])
            pick = keys.argsort(-1)[:, : self.n_points]
            take = lambda t: torch.gather(t, 1, pick.view(*pick.shape, *([1] * (t.dim() - 2))).expand(*pick.shape, *t.shape[2:]))
            points, normals, contact, part, direction = map(take, (points, normals, contact, part, direction))
        if self.augment:
            rot = random_rotations(len(rows), self.max_angle, generator)        # [B, 3, 3]
            points = points @ rot.transpose(1, 2)
            normals = normals @ rot.transpose(1, 2)
            # contact, part and direction are invariant under a rotation of the whole scene
        return Batch(torch.cat([points, normals], -1), contact, part, direction, rows)


# --------------------------------------------------------------------------- checkpoints


def _load_file(path: Path, what: str) -> dict:
    if not path.is_file():
        raise CgenError(f"{path}: {what} not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zips, wrong formats, unpickling errors
        raise CgenError(f"{path}: not a readable {what} ({one_line(exc)})") from exc
    if not isinstance(data, dict):
        raise CgenError(f"{path}: not a cgen-tool {what}")
    return data


def load_checkpoint(path: str | os.PathLike) -> dict:
    """A training checkpoint (``last.pt`` / ``best.pt``) as a dict; one-line :class:`CgenError` if unusable."""
    path = Path(path)
    data = _load_file(path, "training checkpoint")
    if data.get("format") != CHECKPOINT_FORMAT or not {"config", "model", "optimizer", "epoch"} <= set(data):
        raise CgenError(f"{path}: not a cgen-tool training checkpoint")
    return data


def _save(obj: dict, path: Path) -> None:
    with atomic_write(path) as handle:
        torch.save(obj, handle)


def _build_model(config_dict, state_dict, where: Path) -> ContactGenCVAE:
    try:
        config = CVAEConfig.from_dict(dict(config_dict))
        model = ContactGenCVAE(config)
    except Exception as exc:
        raise CgenError(f"{where}: invalid model config ({one_line(exc)})") from exc
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()})
    except Exception as exc:
        raise CgenError(f"{where}: weights do not match the model config ({one_line(exc)})") from exc
    return model


def export_model(checkpoint: str | os.PathLike | dict, path: str | os.PathLike, half: bool = False,
                 latent_bank: LatentBank | None = None) -> Path:
    """Write a small inference-only model file: the weights (float32, or float16 with
    ``half``), the config and metadata (epoch, validation loss, parameter count, ...), and
    the ``latent_bank`` to sample from (:func:`encode_latent_bank`, in float16) where given.
    ``checkpoint`` is a training checkpoint file or its loaded dict."""
    source = "" if isinstance(checkpoint, dict) else str(checkpoint)
    ckpt = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint)
    model = _build_model(ckpt["config"], ckpt["model"], Path(source or "checkpoint"))
    dtype = torch.float16 if half else torch.float32
    state = {k: (v.to(dtype) if v.is_floating_point() else v).clone() for k, v in model.state_dict().items()}
    history = ckpt.get("history") or []
    payload = {
        "format": MODEL_FORMAT, "version": FORMAT_VERSION,
        "config": model.config.to_dict(), "state_dict": state,
        "metadata": {"epoch": int(ckpt["epoch"]), "step": int(ckpt.get("step", 0)),
                     "val_loss": ckpt.get("best_val"),
                     "last_epoch": history[-1] if history else None,
                     "parameters": parameter_count(model), "dtype": str(dtype).replace("torch.", ""),
                     "torch": str(torch.__version__), "source": source,
                     "created": datetime.now(timezone.utc).isoformat(timespec="seconds")},
    }
    if latent_bank is not None:
        payload["latent_bank"] = {"mean": latent_bank.mean.half().clone(), "std": latent_bank.std.half().clone()}
        _read_bank(payload["latent_bank"], model.config.latent, Path(source or "checkpoint"))
    path = Path(path)
    _save(payload, path)
    return path


def load_model(path: str | os.PathLike) -> ContactGenCVAE:
    """A :class:`ContactGenCVAE` in eval mode (float32) from a model file written by
    :func:`export_model` (or from a training checkpoint). Missing, truncated or foreign
    files raise a one-line :class:`CgenError`. The file's metadata is ``model.metadata``."""
    path = Path(path)
    data = _load_file(path, "model file")
    if data.get("format") == CHECKPOINT_FORMAT and "model" in data and "config" in data:
        state, meta = data["model"], {"epoch": data.get("epoch"), "val_loss": data.get("best_val")}
    elif data.get("format") == MODEL_FORMAT and "state_dict" in data and "config" in data:
        if data.get("version", 0) > FORMAT_VERSION:
            raise CgenError(f"{path}: model file version {data['version']} is newer than this cgen-tool reads")
        state, meta = data["state_dict"], dict(data.get("metadata") or {})
    else:
        raise CgenError(f"{path}: not a cgen-tool CVAE model file")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CgenError(f"{path}: not a cgen-tool CVAE model file (bad weights)")
    model = _build_model(data["config"], state, path)
    model.metadata = meta
    if data.get("latent_bank") is not None:
        model.latent_bank = _read_bank(data["latent_bank"], model.config.latent, path)
    return model.eval()


def _read_bank(stored, latent: int, where: Path) -> LatentBank:
    try:
        bank = LatentBank(stored["mean"].float(), stored["std"].float())
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        raise CgenError(f"{where}: bad latent bank ({one_line(exc)})") from None
    if bank.mean.shape[2] != latent or not (torch.isfinite(bank.mean).all() and torch.isfinite(bank.std).all()):
        raise CgenError(f"{where}: bad latent bank (codes of {bank.mean.shape[2]} values, or not finite; "
                        f"the model's are {latent})")
    return bank


@torch.no_grad()
def encode_latent_bank(model: ContactGenCVAE, cache: MapsCache, split: str = "train",
                       batch: int = 32) -> LatentBank:
    """The posterior codes of every ``split`` map of ``cache`` (all its points, unrotated):
    what :meth:`ContactGenCVAE.sample` draws from once :func:`export_model` stores them."""
    data = MapsDataset(cache, split, augment=False)
    if len(data) == 0:
        raise CgenError(f"{cache.source or 'maps cache'}: no {split} maps to encode")
    model.eval()
    means, stds = [], []
    for start in range(0, len(data), batch):
        b = data.batch(np.arange(start, min(start + batch, len(data))))
        post = model.encode(model.features(b.obj), b.contact, b.part, b.direction)
        means.append(torch.stack([post[k][0] for k in CODES], 1))
        stds.append(torch.stack([(0.5 * post[k][1]).exp() for k in CODES], 1))
    return LatentBank(torch.cat(means), torch.cat(stds))


# --------------------------------------------------------------------------- training


def kl_weight(step: int, warmup_steps: float, final: float) -> float:
    """Linear KL annealing: 0 at step 0, ``final`` from ``warmup_steps`` on."""
    return final if warmup_steps <= 0 else final * min(1.0, step / warmup_steps)


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + epoch * 7_919 + 17) % (2**63))


@torch.no_grad()
def evaluate(model: ContactGenCVAE, dataset: MapsDataset, batch_size: int, seed: int = 0) -> dict[str, float]:
    """Mean loss terms over a dataset (eval mode, fixed noise, full KL weight), per example."""
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed + 12345)
    sums = {k: 0.0 for k in LOSS_TERMS}
    try:
        for start in range(0, len(dataset), batch_size):
            b = dataset.batch(np.arange(start, min(start + batch_size, len(dataset))), g)
            out = model(b.obj, b.contact, b.part, b.direction, generator=g)
            terms = model.loss(out, b.contact, b.part, b.direction)
            for k in LOSS_TERMS:
                sums[k] += float(terms[k]) * len(b.index)
    finally:
        model.train(was_training)
    return {k: v / max(len(dataset), 1) for k, v in sums.items()}


def train(cache: MapsCache | str | os.PathLike, out_dir: str | os.PathLike, config: CVAEConfig | None = None,
          epochs: int = 50, batch_size: int = 32, lr: float = 1e-3, seed: int = 0, resume: bool = True, *,
          kl_warmup_epochs: float = 10.0, n_points: int | None = None, progress: bool = True,
          threads: int | None = None, log: Callable[[str], None] | None = None, wait: bool = False,
          init: str | os.PathLike | None = None) -> dict:
    """Train (or continue training) a CVAE on a maps cache; checkpoints go to ``out_dir``.

    ``config``: the model; ``None`` means the default CPU config for a fresh run and the
    checkpoint's own config when resuming (an explicit config must then match it).
    ``epochs`` is the total to reach, so a resumed run trains ``epochs - done`` more.
    ``kl_warmup_epochs``: length of the linear KL warm-up. ``n_points``: train on random
    subsets of this many points per example. ``threads``: torch CPU threads for the run
    (restored afterwards; 1 is steadier on a machine shared with other jobs). ``log``: a
    callable for one-line messages (default: tqdm.write). ``init``: a fresh run starts from this
    model file's weights and config (fine-tuning, e.g. the shipped model on hand-on-hand data;
    a 16-label model on a two-hand cache starts as :func:`two_hand_model` of it); a resumed
    run ignores it. ``out_dir`` is locked for the run
    (:mod:`cgen_tool.core.lock`; ``wait``: wait for another run on it rather than fail). Returns
    ``{"epoch", "best_val", "last", "best", "history"}``.
    """
    from cgen_tool.core.lock import output_lock

    before = torch.get_num_threads()
    with output_lock(Path(out_dir), inside=True, wait=wait, on_wait=log):
        torch.set_num_threads(threads or before)
        try:
            return _train(cache, out_dir, config, epochs, batch_size, lr, seed, resume,
                          kl_warmup_epochs, n_points, progress, log, init)
        finally:
            torch.set_num_threads(before)


def _train(cache, out_dir, config, epochs, batch_size, lr, seed, resume, kl_warmup_epochs, n_points,
           progress, log, init=None) -> dict:
    from tqdm import tqdm

    say = log or tqdm.write
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise CgenError(f"epochs and batch size must be >= 1 and lr > 0 (got {epochs}, {batch_size}, {lr})")
    cache = cache if isinstance(cache, MapsCache) else MapsCache.load(cache)
    out = ensure_writable_dir(out_dir)
    last_path, best_path = out / "last.pt", out / "best.pt"

    ckpt = None
    if resume and last_path.exists():
        try:
            ckpt = load_checkpoint(last_path)
        except CgenError as exc:
            raise CgenError(f"{exc}; use --no-resume (resume=False) to start over") from exc
        saved = CVAEConfig.from_dict(dict(ckpt["config"]))
        if config is not None and config != saved:
            raise CgenError(f"{last_path}: was trained with a different model config; "
                            "resume with the same one, or use --no-resume or another --out")
        config = saved
    start = None
    if ckpt is None and init is not None:
        start = load_model(init)
        if start.config.n_parts == N_PARTS and cache.n_parts == 2 * N_PARTS:
            start = two_hand_model(start)      # a one-hand model as the start of a two-hand one
        if config is not None and config != start.config:
            raise CgenError(f"{init}: its model config differs from the one asked for; leave --model out to "
                            "fine-tune it as it is")
        config = start.config
    if ckpt is None and start is None:     # a fresh model: its size from ``config``, its labels from the data
        config = replace(config or CVAEConfig(), n_parts=cache.n_parts)
    if config.n_parts != cache.n_parts:
        raise CgenError(f"{cache.source or 'maps cache'}: has {cache.n_parts} part labels, the model "
                        f"{config.n_parts}; a two-hand cache trains a two-hand model")

    train_set = MapsDataset(cache, "train", augment=True, n_points=n_points, seed=seed)
    val_set = MapsDataset(cache, "val", augment=False, n_points=n_points, seed=seed)
    if len(train_set) == 0:
        raise CgenError(f"{cache.source or 'maps cache'}: no examples in the 'train' split")

    torch.manual_seed(seed)
    model = ContactGenCVAE(config)
    if start is not None:
        model.load_state_dict(start.state_dict())
        say(f"starting from the weights of {init}")
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    start_epoch, step, best_val, history = 0, 0, math.inf, []
    if ckpt is not None:
        try:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
        except Exception as exc:
            raise CgenError(f"{last_path}: checkpoint does not fit its model ({one_line(exc)})") from exc
        for group in optimizer.param_groups:
            group["lr"] = lr
        start_epoch, step = int(ckpt["epoch"]), int(ckpt.get("step", 0))
        best_val = float(ckpt.get("best_val") if ckpt.get("best_val") is not None else math.inf)
        history = list(ckpt.get("history") or [])
        if "rng" in ckpt and "torch" in ckpt["rng"]:
            torch.set_rng_state(ckpt["rng"]["torch"])
        if start_epoch >= epochs:
            say(f"{last_path}: already trained for {start_epoch} epochs (asked for {epochs}); nothing to do")
        else:
            say(f"resuming from {last_path} at epoch {start_epoch}")

    steps_per_epoch = math.ceil(len(train_set) / batch_size)
    warmup_steps = kl_warmup_epochs * steps_per_epoch
    if len(val_set) == 0:
        say("no 'val' examples: best.pt follows the training loss")
    model.train()
    for epoch in range(start_epoch, epochs):
        t0 = time.perf_counter()
        g = _epoch_generator(seed, epoch)
        order = torch.randperm(len(train_set), generator=g).numpy()
        sums = {k: 0.0 for k in LOSS_TERMS}
        seen = 0
        bar = tqdm(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{epochs}", unit="batch",
                   disable=not progress, leave=False, dynamic_ncols=True)
        try:
            for start in range(0, len(order), batch_size):
                b = train_set.batch(order[start:start + batch_size], g)
                beta = kl_weight(step, warmup_steps, config.lambda_kl)
                out_ = model(b.obj, b.contact, b.part, b.direction, generator=g)
                terms = model.loss(out_, b.contact, b.part, b.direction, kl_weight=beta)
                optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                optimizer.step()
                step += 1
                n = len(b.index)
                seen += n
                values = {k: float(terms[k].detach()) for k in LOSS_TERMS}
                if not math.isfinite(values["total"]):
                    raise CgenError(f"training diverged at epoch {epoch + 1}, step {step} (loss {values['total']}); "
                                    f"try a lower --lr; {last_path} holds the last good epoch")
                for k in LOSS_TERMS:
                    sums[k] += values[k] * n
                bar.update(1)
                bar.set_postfix({"loss": f"{values['total']:.4g}", "C": f"{values['contact']:.3g}",
                                 "P": f"{values['part']:.3g}", "D": f"{values['direction']:.3g}",
                                 "KL": f"{values['kl']:.3g}", "beta": f"{beta:.3g}"}, refresh=False)
        finally:
            bar.close()
        train_terms = {k: v / seen for k, v in sums.items()}
        val_terms = evaluate(model, val_set, batch_size, seed) if len(val_set) else None
        # the selection score uses the full KL weight so it compares across the warm-up
        score = val_terms["total"] if val_terms else train_terms["rec"] + config.lambda_kl * train_terms["kl"]
        improved = score < best_val
        best_val = min(best_val, score)
        record = {"epoch": epoch + 1, "step": step, "kl_weight": kl_weight(step, warmup_steps, config.lambda_kl),
                  "seconds": round(time.perf_counter() - t0, 3), "train": train_terms, "val": val_terms}
        history.append(record)
        checkpoint = {
            "format": CHECKPOINT_FORMAT, "version": FORMAT_VERSION, "config": config.to_dict(),
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "epoch": epoch + 1, "step": step, "best_val": best_val, "history": history,
            "rng": {"torch": torch.get_rng_state(), "epoch_generator": g.get_state()},
            "train": {"batch_size": batch_size, "lr": lr, "seed": seed, "kl_warmup_epochs": kl_warmup_epochs,
                      "n_points": n_points, "epochs": epochs, "data": cache.source},
        }
        _save(checkpoint, last_path)
        if improved:
            _save(checkpoint, best_path)
        with atomic_write(out / "history.json", "w") as handle:
            json.dump(history, handle, indent=1)
        val_text = f"val {val_terms['total']:.4g}" if val_terms else "no val"
        say(f"epoch {epoch + 1}/{epochs}: train {train_terms['total']:.4g} (C {train_terms['contact']:.3g} "
            f"P {train_terms['part']:.3g} D {train_terms['direction']:.3g} KL {train_terms['kl']:.3g}) "
            f"{val_text}{' *best*' if improved else ''} [{record['seconds']:.0f} s]")
    done = history[-1]["epoch"] if history else start_epoch
    return {"epoch": done, "best_val": best_val, "last": last_path,
            "best": best_path if best_path.exists() else None, "history": history}
