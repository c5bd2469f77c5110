"""Two hands against each other: how far each hand's skin lies inside, or off, the other.

Whatever poses two hands together uses this one term: the sequence clean-up
(:mod:`cgen_tool.contact.sequence_cleanup`), and the two-hand solvers. Each hand watches
a spread of its own vertices (:meth:`~cgen_tool.hand.model.HandModel.spread_vertices`) and
looks them up in the other hand's posed :class:`~cgen_tool.hand.sdf.PiecewiseHandSDF`, both
ways: a fingertip of one hand inside the other's palm and a knuckle of the other inside the
first's fingers are both seen. Distances are differentiable in both hands' poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cgen_tool.hand.model import HandPose
from cgen_tool.hand.sdf import PiecewiseHandSDF

# Vertices watched per part: 48 of the built-in hand's 1610 (at most 16 x 48 = 768) leave no
# gap wider than about 3 mm on a finger, less than a fingertip's radius.
WATCH_PER_PART = 48


@dataclass
class HandHandDistances:
    """Signed distances (metres, negative inside) of each hand's watched vertices to the other hand."""

    a_in_b: torch.Tensor   # [B, Na]: hand A's watched vertices to hand B
    b_in_a: torch.Tensor   # [B, Nb]

    def penetration(self) -> torch.Tensor:
        """``[B]`` metres summed over the watched vertices inside the other hand, both ways:
        a penalty whose gradient pushes every such vertex out."""
        return torch.relu(-self.a_in_b).sum(1) + torch.relu(-self.b_in_a).sum(1)

    def depth(self) -> torch.Tensor:
        """``[B]`` metres of the deepest watched vertex inside the other hand (0 when none is)."""
        return torch.clamp(-self.gap(), min=0.0)

    def gap(self) -> torch.Tensor:
        """``[B]`` metres between the hands: the nearest watched vertex's distance, negative
        when they interpenetrate."""
        return torch.minimum(self.a_in_b.amin(1), self.b_in_a.amin(1))


class HandHandTerm:
    """Hand A's and hand B's watched vertices, and each hand's SDF at its shape.

    Args:
        sdf_a, sdf_b: the two hands' piecewise SDFs, built at the shapes they are posed with.
        watch_a, watch_b: the vertex indices each hand watches (see :meth:`for_hands`).
    """

    def __init__(self, sdf_a: PiecewiseHandSDF, sdf_b: PiecewiseHandSDF, watch_a: torch.Tensor, watch_b: torch.Tensor):
        self.sdf_a, self.sdf_b = sdf_a, sdf_b
        self.watch_a, self.watch_b = watch_a, watch_b

    @classmethod
    def for_hands(cls, sdf_a: PiecewiseHandSDF, sdf_b: PiecewiseHandSDF, per_part: int = WATCH_PER_PART,
                  shape_a: torch.Tensor | None = None, shape_b: torch.Tensor | None = None) -> "HandHandTerm":
        """Each hand (the SDFs' own) watching ``per_part`` vertices of each part, spread at its shape."""
        return cls(sdf_a, sdf_b, sdf_a.hand.spread_vertices(per_part, shape_a),
                   sdf_b.hand.spread_vertices(per_part, shape_b))

    def distances(self, posed_a: HandPose, posed_b: HandPose, reach: float | tuple[torch.Tensor, torch.Tensor] = 0.0,
                  watched_only: bool = False) -> HandHandDistances:
        """Both hands' watched vertices against the other hand, for a batch of B pairs.

        With ``watched_only`` the poses hold the watched vertices alone, skinned with
        ``hand.skin(..., only=term.watch_a)`` (and ``watch_b``), which is cheaper.

        ``reach`` (metres) is how far from the other hand a distance is exact: beyond it the
        value is a lower bound that still exceeds ``reach`` (see
        :meth:`~cgen_tool.hand.sdf.PiecewiseHandSDF.part_distances`), and most lookups are
        skipped. The default 0 keeps only depths exact, which is all a penetration penalty
        needs. It may also be a pair of per-vertex reaches ``([B, Na], [B, Nb])``.
        """
        reach_a, reach_b = reach if isinstance(reach, tuple) else (reach, reach)

        def cutoff(value: float | torch.Tensor) -> float | torch.Tensor:
            return value[..., None] if isinstance(value, torch.Tensor) else value

        points_a = posed_a.vertices if watched_only else posed_a.vertices[:, self.watch_a]
        points_b = posed_b.vertices if watched_only else posed_b.vertices[:, self.watch_b]
        a_in_b = self.sdf_b.part_distances(points_a, posed_b, cutoff(reach_a)).amin(-1)
        b_in_a = self.sdf_a.part_distances(points_b, posed_a, cutoff(reach_b)).amin(-1)
        return HandHandDistances(a_in_b, b_in_a)
