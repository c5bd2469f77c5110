"""The data a hand is made of, independent of where it came from (built-in or MANO).

A :class:`HandAsset` is plain numpy: rest geometry at the default shape, skinning weights
on MANO's 16 joints, part labels, anatomical joint frames and a shape space. The
:class:`~cgen_tool.hand.model.HandModel` turns it into batched torch kinematics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import JOINT_PARENTS, MIRROR, NUM_JOINTS
from cgen_tool.core.paths import model_dir

def parts_that_may_overlap() -> np.ndarray:
    """``[16, 16]`` True where the skins of two parts overlap in a healthy hand, so that one
    lying inside the other is no self-penetration: a part and itself, parent and child,
    the thumb's proximal phalanx and the palm (the palm holds the thenar muscles around
    the thumb's metacarpal, whose own part is tiny), and the proximal phalanges of
    neighbouring fingers, which the skin webs together."""
    allowed = np.eye(NUM_JOINTS, dtype=bool)
    pairs = [(child, parent) for child, parent in enumerate(JOINT_PARENTS) if parent >= 0]
    pairs += [(14, 0), (1, 4), (4, 10), (10, 7)]
    for a, b in pairs:
        allowed[a, b] = allowed[b, a] = True
    return allowed


class ShapeSpace(Protocol):
    """Maps shape parameters ``[B, S]`` to offsets from the default rest shape."""

    names: tuple[str, ...]
    default: np.ndarray

    def offsets(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, S] -> (vertex offsets [B, V, 3], joint offsets [B, 16, 3])``."""

    def mirrored(self) -> "ShapeSpace": ...


def _reflect(points: np.ndarray) -> np.ndarray:
    return points @ MIRROR


@dataclass(frozen=True)
class PhenotypeShapes:
    """MakeHuman phenotypes (gender, age, muscle, weight, height, proportions in [0, 1]).

    As in anny, each blend-shape term is a product of piecewise-linear weights, one
    variation per phenotype, so the map is multilinear rather than linear.
    """

    names: tuple[str, ...]
    default: np.ndarray             # [S]
    anchors: np.ndarray             # [S, A] anchor values per phenotype, NaN-padded
    term_variation: np.ndarray      # [T, S] which anchor each term uses per phenotype, -1 none
    term_constant: np.ndarray       # [T] folded weights of the phenotypes kept at default
    projection: np.ndarray          # [T, K] terms -> blend shape coefficients
    default_coeff: np.ndarray       # [K] coefficients at the default phenotype
    vertex_blendshapes: np.ndarray  # [K, V, 3]
    joint_blendshapes: np.ndarray   # [K, 16, 3]

    def coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        """``[B, S] -> [B, K]`` blend-shape coefficients (values clamp to the anchors)."""
        dtype, device = torch.float64, shape.device
        shape = shape.to(dtype)
        term = torch.as_tensor(self.term_constant, dtype=dtype, device=device).expand(shape.shape[0], -1)
        for p in range(len(self.names)):
            anchors = torch.as_tensor(self.anchors[p][~np.isnan(self.anchors[p])], dtype=dtype, device=device)
            value = shape[:, p].clamp(anchors[0], anchors[-1])
            # hat-function weights of value on each anchor
            upper = torch.searchsorted(anchors, value.contiguous()).clamp(1, len(anchors) - 1)
            lo, hi = anchors[upper - 1], anchors[upper]
            alpha = (value - lo) / (hi - lo)
            weights = torch.zeros(shape.shape[0], len(anchors), dtype=dtype, device=device)
            weights = weights.scatter(1, (upper - 1)[:, None], (1 - alpha)[:, None])
            weights = weights.scatter_add(1, upper[:, None], alpha[:, None])
            variation = torch.as_tensor(self.term_variation[:, p], dtype=torch.long, device=device)
            used = variation >= 0
            factor = torch.where(used, weights[:, variation.clamp(min=0)], torch.ones((), dtype=dtype))
            term = term * factor
        return term @ torch.as_tensor(self.projection, dtype=dtype, device=device)

    def offsets(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f64 = dict(dtype=torch.float64, device=shape.device)
        delta = self.coefficients(shape) - torch.as_tensor(self.default_coeff, **f64)
        dv = torch.einsum("bk,kvc->bvc", delta, torch.as_tensor(self.vertex_blendshapes, **f64))
        dj = torch.einsum("bk,kjc->bjc", delta, torch.as_tensor(self.joint_blendshapes, **f64))
        return dv.to(shape.dtype), dj.to(shape.dtype)

    def mirrored(self) -> "PhenotypeShapes":
        return dataclasses.replace(
            self,
            vertex_blendshapes=_reflect(self.vertex_blendshapes),
            joint_blendshapes=_reflect(self.joint_blendshapes),
        )


@dataclass(frozen=True)
class LinearShapes:
    """MANO-style linear shape space: offsets = betas · shapedirs; joints regressed from vertices."""

    names: tuple[str, ...]
    default: np.ndarray          # [S] zeros
    shapedirs: np.ndarray        # [S, V, 3]
    joint_regressor: np.ndarray  # [16, V]

    def offsets(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        like = dict(dtype=shape.dtype, device=shape.device)
        dv = torch.einsum("bs,svc->bvc", shape, torch.as_tensor(self.shapedirs, **like))
        dj = torch.einsum("jv,bvc->bjc", torch.as_tensor(self.joint_regressor, **like), dv)
        return dv, dj

    def mirrored(self) -> "LinearShapes":
        return dataclasses.replace(self, shapedirs=_reflect(self.shapedirs))


@dataclass(frozen=True)
class HandAsset:
    """A right or left hand at rest, with everything needed to pose and reshape it.

    Rest frames of the joints are world-aligned (as in MANO), so a pose is 16
    axis-angle rotations in MANO's layout. ``joint_frames`` holds, per joint, the
    anatomical axes (columns: flexion axis, bone axis, palmar axis) used for limits.
    """

    name: str
    side: str
    vertices: np.ndarray        # [V, 3] rest vertices at the default shape, metres
    faces: np.ndarray           # [F, 3] closed surface (wrist capped), outward winding
    weights: np.ndarray         # [V, 16] skinning weights, rows sum to 1
    part_labels: np.ndarray     # [V] in 0..15, the part each vertex belongs to
    joints: np.ndarray          # [16, 3] rest joint positions at the default shape
    tip_vertices: np.ndarray    # [5] vertex index of each fingertip keypoint
    joint_frames: np.ndarray    # [16, 3, 3] anatomical frames (right-handed)
    rest_flexion: np.ndarray    # [16] flexion of each joint at rest relative to a straight finger
    shape_space: ShapeSpace
    uv: np.ndarray | None = None           # [U, 2]
    face_uv: np.ndarray | None = None      # [F, 3] indices into uv
    pose_blendshapes: np.ndarray | None = None  # [135, V, 3] MANO pose correctives
    provenance: str = ""
    licence: str = ""

    def mirrored(self) -> "HandAsset":
        """The other hand: geometry reflected, winding reversed, frames kept right-handed."""
        flip_x = np.diag([-1.0, 1.0, 1.0])
        return dataclasses.replace(
            self,
            side="left" if self.side == "right" else "right",
            vertices=_reflect(self.vertices),
            faces=self.faces[:, ::-1].copy(),
            face_uv=None if self.face_uv is None else self.face_uv[:, ::-1].copy(),
            joints=_reflect(self.joints),
            joint_frames=MIRROR @ self.joint_frames @ flip_x,
            shape_space=self.shape_space.mirrored(),
            pose_blendshapes=None if self.pose_blendshapes is None else _reflect_pose_blendshapes(self.pose_blendshapes),
        )


def _reflect_pose_blendshapes(posedirs: np.ndarray) -> np.ndarray:
    """Pose correctives follow ``R - I``; under reflection R -> M R M, so entries permute signs."""
    sign = np.outer(np.diag(MIRROR), np.diag(MIRROR)).reshape(-1)  # sign of M R M entry-wise
    signs = np.tile(sign, 15)[:, None, None]
    return _reflect(posedirs * signs)


BUILTIN_ASSET = "hand_anny.npz"


def load_builtin_asset(path: Path | None = None) -> HandAsset:
    """The shipped MakeHuman-derived right hand (see model/HAND.md)."""
    path = path or model_dir() / BUILTIN_ASSET
    try:
        with np.load(path, allow_pickle=False) as data:
            return _builtin_asset(data)
    except FileNotFoundError:
        raise CgenError(f"{path}: built-in hand asset is missing (rebuild it with scripts/build_hand_asset.py)")
    except KeyError as exc:
        raise CgenError(f"{path}: the hand asset is incomplete ({exc.args[0]}); "
                        "rebuild it with scripts/build_hand_asset.py") from None
    except Exception as exc:  # corrupt zip or npy header
        raise CgenError(f"{path}: cannot read the hand asset ({exc.__class__.__name__})")


def _builtin_asset(data: Mapping[str, np.ndarray]) -> HandAsset:
    shapes = PhenotypeShapes(
        names=tuple(str(n) for n in data["shape_names"]),
        default=data["shape_default"].astype(np.float64),
        anchors=data["shape_anchors"],
        term_variation=data["shape_term_variation"].astype(np.int64),
        term_constant=data["shape_term_constant"],
        projection=data["shape_projection"].astype(np.float64),
        default_coeff=data["shape_default_coeff"],
        vertex_blendshapes=data["vertex_blendshapes"].astype(np.float64),
        joint_blendshapes=data["joint_blendshapes"].astype(np.float64),
    )
    return HandAsset(
        name="builtin",
        side="right",
        vertices=data["vertices"].astype(np.float64),
        faces=data["faces"].astype(np.int64),
        weights=data["weights"].astype(np.float64),
        part_labels=data["part_labels"].astype(np.int64),
        joints=data["joints"].astype(np.float64),
        tip_vertices=data["tip_vertices"].astype(np.int64),
        joint_frames=data["joint_frames"].astype(np.float64),
        rest_flexion=data["rest_flexion"].astype(np.float64),
        shape_space=shapes,
        uv=data["uv"].astype(np.float64),
        face_uv=data["face_uv"].astype(np.int64),
        provenance=str(data["provenance"]),
        licence=str(data["licence"]),
    )
