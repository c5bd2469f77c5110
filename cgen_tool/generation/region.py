""""Grasp here": a region of the object the kept grasps must hold it by.

A region is a ball (a centre and a radius), a painted area (several balls: what the desktop
app's brush strokes give) or an axis-aligned box, given by the artist in the asset file's
own units and axes (what their DCC shows) and turned into the scene frame the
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
MAX_BALLS = 1000              # of a painted region


@dataclass(frozen=True)
class Region:
    """Balls (``balls`` [K, 4]: centre, radius) or a box (``low``, ``high``), in the scene
    frame (metres); ``low`` and ``high`` bound the balls too."""

    low: np.ndarray              # [3] the box's corners, or the balls' bounding box
    high: np.ndarray
    balls: np.ndarray | None = None

    @property
    def centre(self) -> np.ndarray | None:
        """The first ball's centre (a one-ball region's), or None for a box."""
        return None if self.balls is None else self.balls[0, :3]

    @property
    def radius(self) -> float | None:
        return None if self.balls is None else float(self.balls[0, 3])

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3]`` metres -> ``[N]`` bool."""
        points = np.asarray(points, np.float64)
        if self.balls is not None:
            distance = np.linalg.norm(points[..., None, :] - self.balls[:, :3], axis=-1)    # [N, K]
            return np.any(distance <= self.balls[:, 3], axis=-1)
        return np.all((points >= self.low) & (points <= self.high), axis=-1)

    def describe(self) -> str:
        if self.balls is not None and len(self.balls) == 1:
            return f"ball of {self.radius * 100:.3g} cm around ({', '.join(f'{c:.3g}' for c in self.centre)}) m"
        if self.balls is not None:
            return (f"{len(self.balls)} painted balls within ({', '.join(f'{c:.3g}' for c in self.low)}) to "
                    f"({', '.join(f'{c:.3g}' for c in self.high)}) m")
        return f"box ({', '.join(f'{c:.3g}' for c in self.low)}) to ({', '.join(f'{c:.3g}' for c in self.high)}) m"


def parse_region(text: str) -> tuple[str, np.ndarray]:
    """``ball:X,Y,Z,R``, ``balls:X,Y,Z,R;X,Y,Z,R;...`` (a painted area) or
    ``box:X0,Y0,Z0,X1,Y1,Z1`` (file units and axes) -> (kind, numbers: [4], [K, 4] or [6])."""
    kind, _, numbers = text.partition(":")
    sizes = {"ball": 4, "balls": 4, "box": 6}
    if kind not in sizes:
        raise CgenError(f"region {text!r}: write ball:X,Y,Z,R, balls:X,Y,Z,R;X,Y,Z,R;... or box:X0,Y0,Z0,X1,Y1,Z1 "
                        "(the asset's units and axes)")
    groups = numbers.split(";") if kind == "balls" else [numbers]
    if len(groups) > MAX_BALLS:
        raise CgenError(f"region {text[:40]!r}...: at most {MAX_BALLS} balls")
    try:
        rows = [[float(v) for v in group.split(",")] for group in groups]
    except ValueError:
        raise CgenError(f"region {text!r}: the values must be numbers") from None
    if any(len(row) != sizes[kind] or not np.isfinite(row).all() for row in rows):
        raise CgenError(f"region {text!r}: a {kind.rstrip('s')} takes {sizes[kind]} finite numbers")
    values = np.array(rows, np.float64)
    if kind in ("ball", "balls") and (values[:, 3] <= 0).any():
        raise CgenError(f"region {text!r}: the radius must be above 0")
    values = values if kind == "balls" else values[0]
    if kind == "box" and not (values[:3] < values[3:]).all():
        raise CgenError(f"region {text!r}: each of X0, Y0, Z0 must be below X1, Y1, Z1")
    return kind, values


def region_in_scene(text: str, obj: ObjectMesh) -> Region:
    """The region of ``text`` in ``obj``'s scene frame: scaled by the units it was read in, and
    turned by its up axis as the object was."""
    from cgen_tool.objects.loading import UP_AXES

    kind, values = parse_region(text)
    turn, scale = UP_AXES[obj.up_axis], obj.scale_to_metres
    if kind in ("ball", "balls"):
        balls = np.atleast_2d(values)
        centres = balls[:, :3] @ turn.T * scale
        radii = balls[:, 3:] * scale
        return Region((centres - radii).min(0), (centres + radii).max(0), np.concatenate([centres, radii], axis=1))
    corners = np.array([[x, y, z] for x in values[[0, 3]] for y in values[[1, 4]] for z in values[[2, 5]]])
    turned = corners @ turn.T * scale
    return Region(turned.min(0), turned.max(0))
