"""Hand presets: poses and hand shapes, read from ``presets/poses`` and ``presets/hands``.

A pose preset names each finger joint's (flexion, abduction, twist) in degrees, as an
artist thinks of them: flexion 0 is a straight finger (the thumb's base: its rest),
abduction and twist are relative to rest. A pose file may instead give the raw 48
MANO-layout axis-angle values under ``"pose"`` (radians).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MAX_ANGLE_RAD, MAX_SHAPE, PART_NAMES, POSE_DIM
from cgen_tool.core.presets import finite_numbers, load_preset, read_json
from cgen_tool.hand.limits import JOINT_KIND
from cgen_tool.hand.model import HandModel


def pose_from_spec(spec: dict[str, Any], hand: HandModel, source: str) -> torch.Tensor:
    """A ``[1, 48]`` pose from a preset or pose-file dictionary (see module docstring)."""
    if "pose" in spec:
        values = finite_numbers(spec["pose"], f"{source}: pose (MANO layout)", POSE_DIM, MAX_ANGLE_RAD)
        return torch.as_tensor(values, dtype=hand.dtype)[None]

    joints = spec.get("joints", {})
    if not isinstance(joints, dict):
        raise CgenError(f"{source}: joints must map joint names to three angles in degrees")
    unknown = set(joints) - set(PART_NAMES[1:])
    if unknown:
        raise CgenError(f"{source}: unknown joint names {sorted(unknown)} (expected {', '.join(PART_NAMES[1:])})")
    angles = np.zeros((15, 3))
    for j, name in enumerate(PART_NAMES[1:]):
        angles[j] = np.radians(finite_numbers(joints.get(name, [0.0, 0.0, 0.0]), f"{source}: joint '{name}' (degrees)", 3,
                                                np.degrees(MAX_ANGLE_RAD)))
        if JOINT_KIND[j] != "thumb_cmc":
            angles[j, 0] -= hand.asset.rest_flexion[j + 1]
    if hand.side == "left":
        angles[:, 1:] *= -1  # mirrored frames flip abduction and twist
    glob = np.radians(finite_numbers(spec.get("global_rotation_deg", [0.0, 0.0, 0.0]), f"{source}: global_rotation_deg", 3,
                                     np.degrees(MAX_ANGLE_RAD)))
    t = lambda a: torch.as_tensor(a, dtype=hand.dtype)[None]  # noqa: E731
    return hand.pose_from_angles(t(glob), t(angles))


def load_pose(name_or_path: str, hand: HandModel) -> torch.Tensor:
    """A named pose preset, or a JSON pose file when the argument is a path."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.exists():
        return pose_from_spec(read_json(path, "pose"), hand, str(path))
    return pose_from_spec(load_preset("poses", name_or_path), hand, f"pose preset '{name_or_path}'")


def load_hand_shape(name: str, hand: HandModel) -> torch.Tensor:
    """``[1, S]`` shape parameters of a hand-shape preset, for the built-in or a MANO hand."""
    spec = load_preset("hands", name)
    source = f"hand preset '{name}'"
    names = hand.asset.shape_space.names
    if hand.asset.name == "mano":
        betas = finite_numbers(spec.get("mano_betas", [0.0] * len(names)), f"{source}: mano_betas", len(names), MAX_SHAPE)
        return torch.as_tensor(betas, dtype=hand.dtype)[None]
    pheno = spec.get("phenotype", {})
    if not isinstance(pheno, dict):
        raise CgenError(f"{source}: phenotype must map phenotype names to values in [0, 1]")
    unknown = set(pheno) - set(names)
    if unknown:
        raise CgenError(f"{source}: unknown phenotypes {sorted(unknown)} (expected {', '.join(names)})")
    values = [float(finite_numbers(pheno.get(n, d), f"{source}: phenotype '{n}'", 1)[0])
              for n, d in zip(names, hand.asset.shape_space.default)]
    if not all(0.0 <= v <= 1.0 for v in values):
        raise CgenError(f"{source}: phenotype values must lie in [0, 1]")
    return torch.as_tensor(values, dtype=hand.dtype)[None]
