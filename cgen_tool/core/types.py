"""The objects that flow through the pipeline: an object, its contact maps, and grasps.

    asset -> ObjectMesh -> ContactMaps (C, P, D per object point) -> solver -> Grasp -> exporters

Plain numpy at this level, so exporters and file formats never need torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ObjectMesh:
    """An object asset in metres, in the scene frame the grasps refer to."""

    name: str
    vertices: np.ndarray            # [V, 3] metres
    faces: np.ndarray               # [F, 3]
    source: str = ""                # the file it came from, if any
    scale_to_metres: float = 1.0    # factor applied to the file's units
    up_axis: str = "y"              # the file's up axis, turned to the scene's +Y (objects.loading.UP_AXES)


@dataclass
class ContactMaps:
    """ContactGen's object-centric representation for N object points.

    ``contact [N]`` in [0, 1]; ``part [N]`` in 0..15, the nearest hand part; ``direction
    [N, 3]`` unit vector from that part's joint towards the point, in the part's frame.
    """

    points: np.ndarray      # [N, 3] object surface points, metres
    normals: np.ndarray     # [N, 3]
    contact: np.ndarray     # [N]
    part: np.ndarray        # [N] int
    direction: np.ndarray   # [N, 3]


@dataclass
class Grasp:
    """One hand posed on an object. Pose, shape and translation in MANO's layout."""

    side: str                           # "right" or "left"
    pose: np.ndarray                    # [48] global axis-angle + 15 joints × 3
    shape: np.ndarray                   # [S] shape parameters of the hand model
    trans: np.ndarray                   # [3] metres
    hand: str = "builtin"               # the hand model the values are for: "builtin" or "mano"
    maps: ContactMaps | None = None     # the maps it was solved from, if any
    scores: dict[str, float] = field(default_factory=dict)
    sample: int | None = None           # two hands of one sample (a pair) share it; None: a sample alone


def sample_groups(grasps: Sequence[Grasp]) -> list[list[int]]:
    """The grasps' indices by sample, in order: a right and a left hand next to each other with
    the same ``sample`` make one (a two-hand pair), every other grasp is a sample alone. What
    one sample numbering (stage variants, files, grasps.json) counts."""
    groups: list[list[int]] = []
    for index, grasp in enumerate(grasps):
        last = groups[-1] if groups else None
        first = grasps[last[0]] if last is not None and len(last) == 1 else None
        if (grasp.sample is not None and first is not None and first.sample == grasp.sample
                and (first.side, grasp.side) == ("right", "left")):
            last.append(index)
        else:
            groups.append([index])
    return groups
