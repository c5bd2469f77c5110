"""How the exported surfaces look, the same in every format: the object grey, red where the
first sample's contact map says the hand touches (a two-hand pair's: red for the right hand,
blue for the left); the hand skin-toned, lighter on the palm side."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.types import Grasp, ObjectMesh, sample_groups
from exporters.animation import palm_normal

if TYPE_CHECKING:
    from cgen_tool.hand.model import HandModel

OBJECT_GREY = (0.7, 0.7, 0.7)
CONTACT_RED = (0.85, 0.1, 0.1)
PAIR_CONTACT = {"right": CONTACT_RED, "left": (0.1, 0.3, 0.85)}   # a two-hand pair's contact, by hand
SKIN_TONE = (0.80, 0.58, 0.47)
PALM_TONE = (0.87, 0.66, 0.58)   # the palm side is lighter and pinker than the back of the hand


def hand_contacts(obj: ObjectMesh, grasps: Sequence[Grasp]) -> dict[str, np.ndarray]:
    """``{side: [V] in [0, 1]}``: the contact maps of the first sample whose grasps carry maps
    (one hand, or a two-hand pair's two, :func:`~cgen_tool.core.types.sample_groups`) moved
    onto the object's vertices (nearest sampled point); empty when no grasp has maps."""
    vertices = np.asarray(obj.vertices, np.float64)
    for group in sample_groups(list(grasps)):
        out = {}
        for grasp in (grasps[i] for i in group if grasps[i].maps is not None):
            _, nearest = cKDTree(np.asarray(grasp.maps.points, np.float64)).query(vertices)
            out[grasp.side] = np.clip(np.asarray(grasp.maps.contact, np.float64)[nearest], 0.0, 1.0)
        if out:
            return out
    return {}


def object_contact(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """``[V]`` the first sample's contact on the object's vertices (a pair's: either hand's, the
    larger), or None when no grasp has a contact map."""
    contacts = hand_contacts(obj, grasps)
    return np.max(np.stack(list(contacts.values())), axis=0) if contacts else None


def object_colors(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """``[V, 3]`` the object's contact colouring (grey to red; a pair's right hand red, its left
    blue), or None when no grasp has a contact map."""
    contacts = hand_contacts(obj, grasps)
    if not contacts:
        return None
    colours = np.tile(np.asarray(OBJECT_GREY), (len(obj.vertices), 1))
    for side, contact in contacts.items():
        tone = np.array(CONTACT_RED if len(contacts) == 1 else PAIR_CONTACT[side])
        colours = (1.0 - contact[:, None]) * colours + contact[:, None] * tone
    return colours


def skin_colors(hand: HandModel) -> np.ndarray:
    """``[V, 3]`` the hand's vertex colours: the skin tone, lighter towards the palm."""
    normals = vertex_normals(np.asarray(hand.asset.vertices), np.asarray(hand.asset.faces))
    palmar = np.clip(normals @ palm_normal(hand), 0.0, 1.0)[:, None]
    return (1.0 - palmar) * np.array(SKIN_TONE) + palmar * np.array(PALM_TONE)
