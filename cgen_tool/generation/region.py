""""Grasp here": a region of the object the kept grasps must hold it by.

A region is a ball (a centre and a radius) or an axis-aligned box, given by the artist in the
asset file's own units and axes (what their DCC shows) and turned into the scene frame the
grasps live in (metres, Y-up) with the same scale and up axis the object was read with.
Generation uses it twice: the CVAE's contact maps are drawn in larger number and those with
the most contact inside are kept, their contact outside the region cleared (the solver then
fits the hand to the region alone); and a solved grasp is kept only when the thumb and at
least two fingers touch the object inside the region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ObjectMesh

MIN_REGION_POINTS = 16        # of the object's 2048 sampled surface points, for a region to be graspable
FINGERS_IN_REGION = 2         # besides the thumb


@dataclass(frozen=True)
class Region:
    """A ball (``centre``, ``radius``) or a box (``low``, ``high``), in the scene frame (metres)."""

    low: np.ndarray              # [3] the box's corners, or the ball's bounding box
    high: np.ndarray
    centre: np.ndarray | None = None
    radius: float | None = None

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3]`` metres -> ``[N]`` bool."""
        points = np.asarray(points, np.float64)
        if self.centre is not None:
            return np.linalg.norm(points - self.centre, axis=-1) <= self.radius
        return np.all((points >= self.low) & (points <= self.high), axis=-1)

    def describe(self) -> str:
        if self.centre is not None:
            return f"ball of {self.radius * 100:.3g} cm around ({', '.join(f'{c:.3g}' for c in self.centre)}) m"
        return f"box ({', '.join(f'{c:.3g}' for c in self.low)}) to ({', '.join(f'{c:.3g}' for c in self.high)}) m"


def parse_region(text: str) -> tuple[str, np.ndarray]:
    """``ball:X,Y,Z,R`` or ``box:X0,Y0,Z0,X1,Y1,Z1`` (file units and axes) -> (kind, numbers)."""
    kind, _, numbers = text.partition(":")
    sizes = {"ball": 4, "box": 6}
    if kind not in sizes:
        raise CgenError(f"region {text!r}: write ball:X,Y,Z,R or box:X0,Y0,Z0,X1,Y1,Z1 (the asset's units and axes)")
    try:
        values = np.array([float(v) for v in numbers.split(",")], np.float64)
    except ValueError:
        raise CgenError(f"region {text!r}: the values must be numbers") from None
    if len(values) != sizes[kind] or not np.isfinite(values).all():
        raise CgenError(f"region {text!r}: a {kind} takes {sizes[kind]} finite numbers")
    if kind == "ball" and values[3] <= 0:
        raise CgenError(f"region {text!r}: the radius must be above 0")
    if kind == "box" and not (values[:3] < values[3:]).all():
        raise CgenError(f"region {text!r}: each of X0, Y0, Z0 must be below X1, Y1, Z1")
    return kind, values


def region_in_scene(text: str, obj: ObjectMesh) -> Region:
    """The region of ``text`` in ``obj``'s scene frame: scaled by the units it was read in, and
    turned by its up axis as the object was."""
    from cgen_tool.objects.loading import UP_AXES

    kind, values = parse_region(text)
    turn, scale = UP_AXES[obj.up_axis], obj.scale_to_metres
    if kind == "ball":
        centre = turn @ values[:3] * scale
        radius = float(values[3] * scale)
        return Region(centre - radius, centre + radius, centre, radius)
    corners = np.array([[x, y, z] for x in values[[0, 3]] for y in values[[1, 4]] for z in values[[2, 5]]])
    turned = corners @ turn.T * scale
    return Region(turned.min(0), turned.max(0))
