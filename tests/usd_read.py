"""Reading a written stage back the way a DCC would: UsdSkel's own skinning of a SkelRoot's mesh."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdSkel


def skinned_points(stage: Usd.Stage, skel_root: str, time: float) -> np.ndarray:
    """UsdSkel's linear blend skinning of the one mesh under ``skel_root`` at ``time``, stage units."""
    root = UsdSkel.Root(stage.GetPrimAtPath(skel_root))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    xforms = cache.GetSkelQuery(binding.GetSkeleton()).ComputeSkinningTransforms(time)
    (target,) = binding.GetSkinningTargets()
    points = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(time)
    assert target.ComputeSkinnedPoints(xforms, points, time)
    return np.array(points, np.float64)
