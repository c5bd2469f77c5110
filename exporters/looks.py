"""How the exported surfaces look, the same in every format: the object grey, red where the
first sample's contact map says the hand touches; the hand skin-toned, lighter on the palm side."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.types import Grasp, ObjectMesh
from exporters.animation import palm_normal

if TYPE_CHECKING:
    from cgen_tool.hand.model import HandModel

OBJECT_GREY = (0.7, 0.7, 0.7)
CONTACT_RED = (0.85, 0.1, 0.1)
SKIN_TONE = (0.80, 0.58, 0.47)
PALM_TONE = (0.87, 0.66, 0.58)   # the palm side is lighter and pinker than the back of the hand


def object_contact(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """The first grasp's contact map moved onto the object's vertices (nearest sampled point)."""
    maps = next((g.maps for g in grasps if g.maps is not None), None)
    if maps is None:
        return None
    _, nearest = cKDTree(np.asarray(maps.points, np.float64)).query(np.asarray(obj.vertices, np.float64))
    return np.clip(np.asarray(maps.contact, np.float64)[nearest], 0.0, 1.0)


def object_colors(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """``[V, 3]`` the object's contact colouring, or None when no grasp has a contact map."""
    contact = object_contact(obj, grasps)
    if contact is None:
        return None
    return (1.0 - contact[:, None]) * np.array(OBJECT_GREY) + contact[:, None] * np.array(CONTACT_RED)


def skin_colors(hand: HandModel) -> np.ndarray:
    """``[V, 3]`` the hand's vertex colours: the skin tone, lighter towards the palm."""
    normals = vertex_normals(np.asarray(hand.asset.vertices), np.asarray(hand.asset.faces))
    palmar = np.clip(normals @ palm_normal(hand), 0.0, 1.0)[:, None]
    return (1.0 - palmar) * np.array(SKIN_TONE) + palmar * np.array(PALM_TONE)
