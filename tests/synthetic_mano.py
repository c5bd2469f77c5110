"""MANO-format files for the tests, made from the built-in hand (no MANO data, no chumpy).

The synthetic hand is the built-in one with its wrist cap removed, placed like MANO's
right hand (fingers along -x, back of the hand +y, thumb on the +z side), with a sparse
joint regressor, linear shape directions and random pose correctives. Its left file is
made the way MANO made MANO_LEFT.pkl: the template reflected along x, the faces and
shapedirs copied unchanged. ``mano_forward`` is MANO's forward model written out from
its definition, the reference the loaders are checked against.
"""

from __future__ import annotations

import contextlib
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import scipy.sparse
from scipy.optimize import nnls
from scipy.spatial.transform import Rotation

from cgen_tool.hand.asset import load_builtin_asset

# The built-in hand's canonical frame -> MANO's right-hand placement.
TO_MANO = np.diag([-1.0, 1.0, -1.0])
WRIST = np.array([0.09, 0.006, 0.006])
KINTREE = np.array([[2**32 - 1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], list(range(16))], dtype=np.int64)
X_REFLECT = np.array([-1.0, 1.0, 1.0])


def synthetic_right() -> dict:
    hand = load_builtin_asset()
    cap = len(hand.vertices) - 1  # the built-in hand's wrist cap is its last vertex
    faces = hand.faces[~(hand.faces == cap).any(1)]
    vertices = hand.vertices[:cap] @ TO_MANO + WRIST
    joints = hand.joints @ TO_MANO + WRIST
    # Each joint a non-negative blend of nearby vertices (as MANO's regressor), fitted to the rig.
    regressor = np.zeros((16, cap))
    for j in range(16):
        near = np.argsort(np.linalg.norm(vertices - joints[j], axis=1))[:30]
        system = np.vstack([vertices[near].T * 10.0, np.ones(len(near))])
        regressor[j, near], _ = nnls(system, np.append(joints[j] * 10.0, 1.0))
    weights = hand.weights[:cap] / hand.weights[:cap].sum(1, keepdims=True)
    rng = np.random.default_rng(7)
    centred = vertices - joints[0]
    shapedirs = np.stack([centred * 0.03] + [centred @ rng.normal(0, 0.03, (3, 3)) for _ in range(9)], -1)
    return {
        "v_template": vertices,
        "f": faces.astype(np.uint32),
        "weights": weights,
        "kintree_table": KINTREE,
        "J_regressor": scipy.sparse.csc_matrix(regressor),
        "J": regressor @ vertices,
        "shapedirs": shapedirs,
        "posedirs": rng.normal(0, 1e-3, (cap, 3, 135)),
        "hands_components": np.eye(45),
        "hands_mean": np.zeros(45),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def mano_left(right: dict, copy_shapedirs: bool = True) -> dict:
    """The left file MANO's way: reflected along x; faces (and, as released, shapedirs) copied."""
    entry_sign = np.tile(np.outer(X_REFLECT, X_REFLECT).reshape(-1), 15)
    left = dict(right)
    left["v_template"] = right["v_template"] * X_REFLECT
    left["J"] = right["J"] * X_REFLECT
    left["posedirs"] = right["posedirs"] * X_REFLECT[None, :, None] * entry_sign
    if not copy_shapedirs:
        left["shapedirs"] = right["shapedirs"] * X_REFLECT[None, :, None]
    return left


@contextlib.contextmanager
def fake_chumpy():
    """A module ``chumpy.ch`` with a class ``Ch``, so pickles reference it as MANO's do."""
    ch_module = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x: np.ndarray):
            self.x = x

        def __getstate__(self) -> dict:
            return {"x": self.x, "_depends_on_deps": {}, "_dirty_vars": set()}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch_module.Ch = Ch
    package = types.ModuleType("chumpy")
    package.ch = ch_module
    sys.modules.update({"chumpy": package, "chumpy.ch": ch_module})
    try:
        yield Ch
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def write_mano(path: Path, data: dict, protocol: int = 2) -> Path:
    with fake_chumpy() as Ch:
        raw = pickle.dumps({**data, "shapedirs": Ch(data["shapedirs"])}, protocol=protocol)
    # The module names MANO's Python 2 era files carry.
    for new, old in ((b"numpy._core.multiarray", b"numpy.core.multiarray"), (b"scipy.sparse._csc", b"scipy.sparse.csc")):
        raw = raw.replace(new, old)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(raw)
    return path


def mano_forward(
    m: dict, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and joints of one MANO hand, from its definition."""
    parents = m["kintree_table"][0]
    regressor = m["J_regressor"].toarray()
    v_shaped = m["v_template"] + m["shapedirs"] @ betas
    joints = regressor @ v_shaped
    rot = Rotation.from_rotvec(pose.reshape(16, 3)).as_matrix()
    v_posed = v_shaped + m["posedirs"] @ (rot[1:] - np.eye(3)).reshape(-1)
    world = np.zeros((16, 4, 4))
    for j in range(16):
        local = np.eye(4)
        local[:3, :3] = rot[j]
        local[:3, 3] = joints[j] - (joints[parents[j]] if j else 0.0)
        world[j] = world[parents[j]] @ local if j else local
    skinning = world.copy()
    skinning[:, :3, 3] -= np.einsum("jab,jb->ja", world[:, :3, :3], joints)
    blended = np.einsum("vj,jab->vab", m["weights"], skinning)
    vertices = np.einsum("vab,vb->va", blended[:, :3, :3], v_posed) + blended[:, :3, 3]
    return vertices + trans, world[:, :3, 3] + trans
