"""The hand's skeleton as animators and game engines expect it, shared by the USD and glTF exporters.

Inside the tool the hand is MANO's: 16 joints whose rest frames are world-aligned, so a pose
is 16 rotations in the world's axes. That skins exactly but is useless to an animator: every
bone points along +Y and a finger curl is a different axis per joint. The exported rig:

- 21 joints: the 16 skinning joints, then five fingertip end joints (thumb, index, middle,
  ring, pinky, in MANO's keypoint order) that carry no skin weight and give the last
  phalanges a length in DCCs;
- joint frames that follow the bones: each joint's +Y points at its child (the wrist at the
  middle finger's root, the last phalanges at their tips), +X is the joint's flexion axis
  made orthogonal to it, so every finger curls about its joints' local X (Blender's own bone
  convention), and Z = X x Y; a tip takes its parent's frame. Frames are proper rotations
  on both sides (the left hand's flexion axes are reversed), never reflections;
- names from a naming preset (``presets/export/naming/<name>.json``).

A joint's frame ``B_j`` changes no geometry: with MANO's local rotations ``R_j`` the rig's
local transform of joint ``j`` below parent ``p`` is ``(B_p^T R_j B_j, B_p^T (J_j - J_p))``
and the root's ``(R_0 B_0, root position)``, which composes to MANO's world transforms
times ``B_j``; the bind transforms carry the same ``B_j``, so skinning is unchanged.
Rotations here are column-vector 3x3 matrices; positions in the tool's metres and axes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import JOINT_PARENTS, NUM_JOINTS, PART_NAMES, TIP_NAMES
from cgen_tool.core.presets import load_preset, preset_names

# The last phalanx each fingertip ends (thumb3, index3, middle3, ring3, pinky3).
TIP_PARENTS = (15, 3, 6, 12, 9)
NUM_RIG_JOINTS = NUM_JOINTS + len(TIP_NAMES)
RIG_PARENTS = JOINT_PARENTS + TIP_PARENTS
# The joint each skinning joint's bone points at: the wrist at middle1, a phalanx at the next
# one, a last phalanx at its tip.
BONE_CHILD = tuple([4] + [j + 1 if j % 3 else NUM_JOINTS + TIP_PARENTS.index(j) for j in range(1, NUM_JOINTS)])
# Keys of a naming preset: the joints in rig order.
JOINT_KEYS = ("wrist",) + PART_NAMES[1:] + TIP_NAMES
MAX_INFLUENCES = 4              # joints per vertex, what every DCC's skinning takes
NAMING_KIND = "export/naming"
DEFAULT_NAMING = "cgen"
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SIDE_WORDS = {"right": {"S": "R", "s": "r", "Side": "Right", "side": "right"},
               "left": {"S": "L", "s": "l", "Side": "Left", "side": "left"}}


def naming_names() -> list[str]:
    return preset_names(NAMING_KIND)


def joint_names(side: str, naming: str = DEFAULT_NAMING) -> list[str]:
    """The 21 rig joint names of one side under a naming preset, e.g. ``R_index1``,
    ``index_01_r`` or ``RightHandIndex1``. Checked: every joint named, names unique and
    usable as USD prim names (Blender names bones after them)."""
    spec = load_preset(NAMING_KIND, naming)
    templates = spec.get("joints")
    where = f"naming preset '{naming}'"
    if not isinstance(templates, dict):
        raise CgenError(f"{where}: 'joints' must map each joint to a name")
    missing = [k for k in JOINT_KEYS if k not in templates]
    if missing:
        raise CgenError(f"{where}: no name for {', '.join(missing)}")
    try:
        names = [str(templates[k]).format(**_SIDE_WORDS[side]) for k in JOINT_KEYS]
    except (KeyError, IndexError, ValueError) as exc:
        raise CgenError(f"{where}: a name uses an unknown field ({exc}); use {{S}}, {{s}}, {{Side}} or {{side}}") from None
    bad = [n for n in names if not _IDENTIFIER.match(n)]
    if bad:
        raise CgenError(f"{where}: {bad[0]!r} is not a valid joint name (letters, digits and _ only)")
    if len(set(names)) != len(names):
        raise CgenError(f"{where}: joint names must be unique")
    return names


def joint_paths(names: list[str]) -> list[str]:
    """UsdSkel joint paths from the rig's tree: ``R_wrist/R_index1/R_index2``, ..."""
    paths: list[str] = []
    for j, parent in enumerate(RIG_PARENTS):
        paths.append(names[j] if parent < 0 else f"{paths[parent]}/{names[j]}")
    return paths


@dataclass(frozen=True)
class Rig:
    """One hand shape's skeleton at rest, in the tool's metres and axes."""

    positions: np.ndarray   # [21, 3] joint positions at rest (16 joints, then the 5 tips)
    frames: np.ndarray      # [21, 3, 3] joint axes as columns (x: curl, y: along the bone, z = x cross y)

    @property
    def offsets(self) -> np.ndarray:
        """``[21, 3]`` each joint's position in its parent's frame (the root's: its position)."""
        parents = np.array([max(p, 0) for p in RIG_PARENTS])
        local = np.einsum("jba,jb->ja", self.frames[parents], self.positions - self.positions[parents])
        local[0] = self.positions[0]
        return local

    def local_rotations(self, rotations: np.ndarray) -> np.ndarray:
        """MANO local rotations ``[F, 16, 3, 3]`` -> the rig's local rotations ``[F, 21, 3, 3]``
        (the root's in world axes): ``B_p^T R_j B_j``; the tips never turn."""
        frames = rotations.shape[0]
        full = np.concatenate([rotations, np.broadcast_to(np.eye(3), (frames, len(TIP_NAMES), 3, 3))], 1)
        parents = np.array([max(p, 0) for p in RIG_PARENTS])
        parent_frames = self.frames[parents].copy()
        parent_frames[0] = np.eye(3)
        return np.swapaxes(parent_frames, -1, -2) @ full @ self.frames

    def rest_rotations(self) -> np.ndarray:
        """``[21, 3, 3]`` the rig's local rotations at rest."""
        return self.local_rotations(np.broadcast_to(np.eye(3), (1, NUM_JOINTS, 3, 3)))[0]


def build_rig(rest_joints: np.ndarray, rest_tips: np.ndarray, anatomical_frames: np.ndarray) -> Rig:
    """The rig of one hand shape: ``rest_joints [16, 3]``, ``rest_tips [5, 3]`` (the fingertip
    keypoints, MANO order) and the hand's ``anatomical_frames [16, 3, 3]`` (columns: flexion,
    bone and palmar axes), whose flexion axes give the curl axis."""
    positions = np.concatenate([rest_joints, rest_tips]).astype(np.float64)
    frames = np.empty((NUM_RIG_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        y = positions[BONE_CHILD[j]] - positions[j]
        y /= np.linalg.norm(y)
        x = anatomical_frames[j][:, 0] - (anatomical_frames[j][:, 0] @ y) * y
        x /= np.linalg.norm(x)
        frames[j] = np.stack([x, y, np.cross(x, y)], 1)
    for k, parent in enumerate(TIP_PARENTS):
        frames[NUM_JOINTS + k] = frames[parent]
    return Rig(positions, frames)


def top_influences(weights: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """``[V, 16]`` weights -> (indices, weights) ``[V, k]`` of the k largest, renormalised."""
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(weights, order, 1)
    top = top / top.sum(1, keepdims=True)
    return order.astype(np.int32), top
