"""The user's own MANO model (MANO_RIGHT.pkl / MANO_LEFT.pkl), read without chumpy.

MANO cannot ship with cgen-tool (its licence forbids redistribution), so users who have
registered point ``--mano-dir`` at their copy. The official files are Python 2 pickles
that reference chumpy, a package that no longer installs on current Python. A restricted
unpickler stands chumpy's classes in with a placeholder that keeps the stored value and
refuses every global a MANO file does not need, so reading a file can run no code.

Coordinates. A right hand stays in MANO's own frame, so its poses are MANO's poses. A
left hand follows the project's convention, the right hand reflected by
:data:`~cgen_tool.hand.asset.MIRROR` (z -> -z), whether or not MANO_LEFT.pkl exists, so
left-hand grasps can be solved on the mirrored right hand. MANO_LEFT.pkl is the right
hand reflected along x instead; the loader turns it by :data:`LEFT_FILE_ROTATION` (180°
about y) into that convention. A pose written for MANO's own left model converts with
``axis_angle -> LEFT_FILE_ROTATION @ axis_angle`` for each of the 16 joints and
``trans -> LEFT_FILE_ROTATION @ trans``. The zero pose is MANO's flat hand
(``v_template``): poses from tools that add MANO's ``hands_mean`` need it added first.
:func:`from_mano_layer` converts the values datasets store (InterHand2.6M's NeuralAnnot,
ARCTIC: smplx's layer with ``flat_hand_mean=False``, world frame) into this model's.
"""

from __future__ import annotations

import copyreg
import dataclasses
import functools
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse

from cgen_tool.core.errors import CgenError, one_line
from cgen_tool.core.geometry import unit
from cgen_tool.core.hand_layout import JOINT_PARENTS, NUM_JOINTS, PART_NAMES
from cgen_tool.hand.asset import HandAsset, LinearShapes
from cgen_tool.core.safe_pickle import DATA_GLOBALS, RefusedGlobal, RestrictedUnpickler

if TYPE_CHECKING:
    from cgen_tool.hand.model import HandModel

MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
MANO_VERTEX_COUNT = 778
# Fingertip vertices of MANO's mesh, in keypoint order: thumb, index, middle, ring, pinky.
MANO_TIP_VERTICES = (745, 317, 444, 556, 673)
# Turns MANO_LEFT.pkl (right hand reflected along x) into the right hand reflected along z.
LEFT_FILE_ROTATION = np.diag([-1.0, 1.0, -1.0])
# Datasets' MANO trans is metres (a capture space spans a few): a median beyond this was millimetres.
TRANS_MISREAD_ABOVE_M = 20.0
# Reflecting a rotation along x turns its axis-angle (x, y, z) into (x, -y, -z): -diag(-1, 1, 1).
_X_REFLECT = np.array([-1.0, 1.0, 1.0])
LICENCE = (
    "MANO model data read from the user's own copy of MANO (mano.is.tue.mpg.de). MANO's "
    "licence applies and binds the user; it forbids redistribution, and cgen-tool ships "
    "none of MANO."
)

# Array shapes of the keys used; V vertices, F faces, S shape components.
_SHAPES: dict[str, tuple[int | str, ...]] = {
    "v_template": ("V", 3),
    "f": ("F", 3),
    "weights": ("V", NUM_JOINTS),
    "kintree_table": (2, NUM_JOINTS),
    "J_regressor": (NUM_JOINTS, "V"),
    "shapedirs": ("V", 3, "S"),
    "posedirs": ("V", 3, 9 * (NUM_JOINTS - 1)),
}
_INTEGER_KEYS = ("f", "kintree_table")
# Distal joint and its parent of each fingertip, in keypoint order.
_TIP_BONES = ((15, 14), (3, 2), (6, 5), (12, 11), (9, 8))
_THUMB = (13, 14, 15)


# -- restricted unpickling --------------------------------------------------------------
class _ChumpyValue:
    """Placeholder for a chumpy object: keeps the pickled state instead of running chumpy."""

    chumpy_class = "chumpy"

    def __new__(cls, *args: Any, **kwargs: Any) -> "_ChumpyValue":
        return object.__new__(cls)

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def value(self) -> np.ndarray:
        """The stored value: a plain ``Ch`` keeps it under ``x`` in its state."""
        state = getattr(self, "state", None)
        if not isinstance(state, dict) or state.get("x") is None:
            raise ValueError(f"{self.chumpy_class} holds an expression that only chumpy can evaluate")
        return _plain_array(state["x"])


@functools.lru_cache(maxsize=None)
def _chumpy_stand_in(module: str, name: str) -> type:
    return type(name, (_ChumpyValue,), {"chumpy_class": f"{module}.{name}"})


# Python 2 module names a py2 pickle (or a py3 pickle of protocol < 3) uses.
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}
_SPARSE_CLASSES = frozenset({"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"})


class _MANOUnpickler(RestrictedUnpickler):
    """Resolves only the globals MANO's pickles use: numpy arrays, scipy.sparse and chumpy."""

    # Protocols 0 and 1 rebuild plain objects through copyreg; chumpy's state may hold sets.
    allowed = {**DATA_GLOBALS, ("copyreg", "_reconstructor"): copyreg._reconstructor, ("builtins", "object"): object}

    def resolve(self, module: str, name: str) -> Any | None:
        module = _PY2_MODULES.get(module, module)
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_stand_in(module, name)
        if (module == "scipy.sparse" or module.startswith("scipy.sparse.")) and name in _SPARSE_CLASSES:
            return getattr(scipy.sparse, name)  # old files name private modules (scipy.sparse.csc)
        return super().resolve(module, name)


def _plain_array(value: Any) -> np.ndarray:
    if isinstance(value, _ChumpyValue):
        return value.value()
    if scipy.sparse.issparse(value):
        return np.asarray(value.toarray())
    return np.asarray(value)


def _read_pickle(path: Path) -> dict:
    try:
        with open(path, "rb") as handle:
            data = _MANOUnpickler(handle, encoding="latin1").load()
    except RefusedGlobal as exc:
        raise CgenError(f"{path}: refusing to unpickle {exc}: a MANO file holds only numpy, "
                        "scipy.sparse and chumpy data") from None
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the file ({exc.strerror or one_line(exc)})") from None
    except Exception as exc:  # truncated or corrupt: any failure of the unpickler
        raise CgenError(f"{path}: not a readable MANO pickle ({one_line(exc)})") from None
    if not isinstance(data, dict):
        raise CgenError(f"{path}: not a MANO model (the pickle holds a {type(data).__name__}, not a dict)")
    return data


# -- validation -------------------------------------------------------------------------
def _shape_fits(shape: tuple[int, ...], expected: tuple[int | str, ...], sizes: dict[str, int]) -> bool:
    """Whether ``shape`` matches ``expected``; a named size is bound by its first use."""
    if len(shape) != len(expected):
        return False
    for size, want in zip(shape, expected):
        if isinstance(want, str):
            want = sizes.setdefault(want, size)
        if size != want:
            return False
    return True


def _read_mano(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a MANO pickle, checked: MANO's own layout (shapedirs [V, 3, S], ...)."""
    data = _read_pickle(path)
    missing = [key for key in _SHAPES if key not in data]
    if missing:
        raise CgenError(f"{path}: not a MANO model, missing {', '.join(missing)}")
    arrays: dict[str, np.ndarray] = {}
    sizes: dict[str, int] = {}
    for key, expected in _SHAPES.items():
        try:
            array = _plain_array(data[key])
        except Exception as exc:
            raise CgenError(f"{path}: cannot read {key} ({one_line(exc)})") from None
        if not np.issubdtype(array.dtype, np.number):
            raise CgenError(f"{path}: {key} is not numeric (dtype {array.dtype})")
        if not _shape_fits(array.shape, expected, sizes):
            known = "".join(f", {k}={v}" for k, v in sizes.items() if k in expected)
            spec = "(" + ", ".join(map(str, expected)) + ")"
            raise CgenError(f"{path}: {key} has shape {array.shape}, expected {spec}{known}")
        if key in _INTEGER_KEYS:
            arrays[key] = array.astype(np.int64)
        else:
            arrays[key] = array.astype(np.float64)
            if not np.isfinite(arrays[key]).all():
                raise CgenError(f"{path}: {key} contains NaN or infinite values")

    n = sizes["V"]
    faces = arrays["f"]
    if faces.min(initial=0) < 0 or faces.max(initial=0) >= n:
        raise CgenError(f"{path}: f refers to vertices outside 0..{n - 1}")
    if len(faces) < 4:   # a closed surface has at least four triangles; a faceless hand exports nothing visible
        raise CgenError(f"{path}: f holds {len(faces)} faces; a MANO hand mesh has 1538")
    kintree = arrays["kintree_table"]
    if not (np.array_equal(kintree[1], np.arange(NUM_JOINTS)) and tuple(kintree[0, 1:]) == JOINT_PARENTS[1:]):
        raise CgenError(f"{path}: kintree_table is not MANO's hand skeleton (parents of joints 1..15 "
                        f"{kintree[0, 1:].tolist()}, expected {list(JOINT_PARENTS[1:])})")
    if np.abs(arrays["weights"].sum(1) - 1.0).max() > 1e-3:
        raise CgenError(f"{path}: weights do not sum to 1 per vertex")
    return arrays


# -- left hands ---------------------------------------------------------------------------
def _fix_left_shapedirs(left: dict[str, np.ndarray], right_path: Path) -> bool:
    """Undo the known flaw of MANO_LEFT.pkl: it carries the right hand's shapedirs unchanged
    although its template is reflected along x, so their x components have the wrong sign.
    With MANO_RIGHT.pkl at hand the flaw is detected (identical shapedirs); without it the
    official file, which always has it, is assumed."""
    if right_path.is_file():
        right = _read_mano(right_path)["shapedirs"]
        if right.shape != left["shapedirs"].shape or not np.allclose(right, left["shapedirs"], rtol=0, atol=1e-9):
            return False  # already consistent with its template
    left["shapedirs"][:, 0, :] *= -1.0
    return True


def _rotate_left_file(m: dict[str, np.ndarray]) -> None:
    """MANO_LEFT.pkl's data turned by LEFT_FILE_ROTATION (a diagonal sign matrix Q).

    Points and offsets map as ``p -> Q p``. A pose corrective multiplies an entry of
    ``R - I``; conjugating ``R -> Q R Q`` scales entry (a, b) by ``q_a q_b``, so each
    corrective's column gets that sign too.
    """
    q = np.diag(LEFT_FILE_ROTATION)
    entry_sign = np.tile(np.outer(q, q).reshape(-1), NUM_JOINTS - 1)
    m["v_template"] = m["v_template"] * q
    m["shapedirs"] = m["shapedirs"] * q[None, :, None]
    m["posedirs"] = m["posedirs"] * q[None, :, None] * entry_sign[None, None, :]


# -- geometry -----------------------------------------------------------------------------
def _boundary_loop(path: Path, faces: np.ndarray) -> list[int]:
    """The open boundary of the mesh (MANO's wrist), ordered along the face winding; [] if closed."""
    directed = set(map(tuple, np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).tolist()))
    following: dict[int, int] = {}
    for a, b in sorted(directed):
        if (b, a) not in directed:
            if a in following:
                raise CgenError(f"{path}: the mesh's open boundary is not a simple loop (vertex {a})")
            following[a] = b
    if not following:
        return []
    loop = [min(following)]
    while (nxt := following.get(loop[-1])) != loop[0]:
        if nxt is None or len(loop) > len(following):
            raise CgenError(f"{path}: the mesh's open boundary is not a simple loop (vertex {loop[-1]})")
        loop.append(nxt)
    if len(loop) != len(following):
        raise CgenError(f"{path}: the mesh has several open boundaries; MANO has one, at the wrist")
    return loop


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def _tip_vertices(
    path: Path, vertices: np.ndarray, labels: np.ndarray, joints: np.ndarray, original_count: int
) -> np.ndarray:
    """MANO's standard fingertip vertices, or for another mesh the vertex of each distal
    part furthest along its bone (the rule the built-in hand uses)."""
    if original_count == MANO_VERTEX_COUNT:
        return np.array(MANO_TIP_VERTICES, dtype=np.int64)
    tips = []
    for distal, parent in _TIP_BONES:
        candidates = np.flatnonzero(labels == distal)
        if not len(candidates):
            raise CgenError(f"{path}: no vertex is weighted mostly to {PART_NAMES[distal]}: cannot place its fingertip")
        along = (vertices[candidates] - joints[distal]) @ (joints[distal] - joints[parent])
        tips.append(candidates[np.argmax(along)])
    return np.array(tips, dtype=np.int64)


def _joint_frames(joints: np.ndarray, tips: np.ndarray, side: str) -> np.ndarray:
    """Anatomical frames (columns X flexion axis, Y along the bone, Z palmar), from geometry.

    Y runs from the joint to its child (to the fingertip for distal joints, to the middle
    knuckle for the wrist); Z is the palmar normal made orthogonal to Y; X = Y × Z, so the
    frame is right-handed and a rotation about +X turns Y towards Z: it curls toward the palm.

    The palmar normal is (index knuckle - wrist) × (pinky knuckle - wrist) for a right
    hand; a reflection reverses a cross product, so a left hand takes its negative.

    The thumb lies turned about its own axis, its pad facing the fingers more than out of
    the palm, so it curls across the palm rather than straight down. Its Z is the palmar
    normal plus the unit vector from the joint to the middle of the palm (the mean of the
    wrist and the four knuckles), made orthogonal to Y. On the built-in hand this agrees
    with the rig's hand-authored thumb frames to within 15°, where the bare palmar normal
    is 50-70° off.
    """
    sign = 1.0 if side == "right" else -1.0
    palmar = unit(sign * np.cross(joints[1] - joints[0], joints[7] - joints[0]))
    palm_centre = joints[[0, 1, 4, 7, 10]].mean(0)
    distal_tip = {distal: tips[k] for k, (distal, _) in enumerate(_TIP_BONES)}
    frames = np.zeros((NUM_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        if j == 0:
            end = joints[4]
        elif j in distal_tip:
            end = distal_tip[j]
        else:
            end = joints[j + 1]
        y = unit(end - joints[j])
        z = palmar + unit(palm_centre - joints[j]) if j in _THUMB else palmar
        z = unit(z - (z @ y) * y)
        frames[j] = np.stack([np.cross(y, z), y, z], axis=1)
    return frames


def _rest_flexion(joints: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Flexion of each joint at rest relative to its parent bone (the wrist-to-knuckle line
    stands in for the metacarpal); 0 for the wrist and the thumb's base, which has no
    straight reference."""
    flexion = np.zeros(NUM_JOINTS)
    for j in range(1, NUM_JOINTS):
        if j == _THUMB[0]:
            continue
        local = frames[j].T @ unit(joints[j] - joints[JOINT_PARENTS[j]])
        flexion[j] = np.arctan2(-local[2], local[1])
    return flexion


def _build_asset(path: Path, side: str, m: dict[str, np.ndarray], provenance: str) -> HandAsset:
    """A HandAsset from checked MANO arrays, with the wrist capped so the surface is closed."""
    vertices, faces, weights = m["v_template"], m["f"], m["weights"]
    regressor = m["J_regressor"]
    shapedirs = m["shapedirs"].transpose(2, 0, 1)  # [S, V, 3]
    posedirs = m["posedirs"].transpose(2, 0, 1)    # [135, V, 3]
    original_count = len(vertices)

    loop = _boundary_loop(path, faces)
    if loop:
        # One vertex at the loop's centre, moving with the loop's mean under shape and pose
        # correctives and rigidly with the wrist; the fan's faces run against the loop.
        def with_centre(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a, a[..., loop, :].mean(-2, keepdims=True)], -2)

        centre = original_count
        fan = [[b, a, centre] for a, b in zip(loop, loop[1:] + loop[:1])]
        faces = np.concatenate([faces, np.array(fan, dtype=np.int64)])
        vertices, shapedirs, posedirs = with_centre(vertices), with_centre(shapedirs), with_centre(posedirs)
        weights = np.concatenate([weights, np.eye(NUM_JOINTS)[:1]])
        regressor = np.concatenate([regressor, np.zeros((NUM_JOINTS, 1))], 1)
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()  # normals pointed inward

    joints = regressor @ vertices
    labels = weights.argmax(1)
    tips = _tip_vertices(path, vertices, labels, joints, original_count)
    frames = _joint_frames(joints, vertices[tips], side)
    if not np.isfinite(frames).all():
        raise CgenError(f"{path}: joints regressed from the template are degenerate (coincident joints)")
    return HandAsset(
        name="mano",
        side=side,
        vertices=vertices,
        faces=faces,
        weights=weights,
        part_labels=labels,
        joints=joints,
        tip_vertices=tips,
        joint_frames=frames,
        rest_flexion=_rest_flexion(joints, frames),
        shape_space=LinearShapes(
            names=tuple(f"beta{i}" for i in range(len(shapedirs))),
            default=np.zeros(len(shapedirs)),
            shapedirs=shapedirs,
            joint_regressor=regressor,
        ),
        pose_blendshapes=posedirs,
        provenance=provenance,
        licence=LICENCE,
    )


def read_hands_mean(mano_dir: Path, side: str) -> np.ndarray:
    """``[45]`` MANO's mean finger pose for ``side``, in its own file's frame (axis-angle per
    joint). Without MANO_LEFT.pkl the left one is the right one reflected along x, as MANO
    made its left hand."""
    path = Path(mano_dir) / MANO_FILES[side]
    if side == "left" and not path.is_file():
        return (read_hands_mean(mano_dir, "right").reshape(15, 3) * -_X_REFLECT).reshape(45)
    data = _read_pickle(path)
    try:
        mean = _plain_array(data["hands_mean"]).astype(np.float64).reshape(45)
    except KeyError:
        raise CgenError(f"{path}: no hands_mean (MANO's mean finger pose); is it a MANO model file?") from None
    except (TypeError, ValueError):
        raise CgenError(f"{path}: hands_mean must hold 45 numbers") from None
    if not np.isfinite(mean).all():
        raise CgenError(f"{path}: hands_mean contains NaN or infinite values")
    return mean


def from_mano_layer(hand: HandModel, pose: np.ndarray, shape: np.ndarray, trans: np.ndarray,
                    hands_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pose [F, 48], trans [F, 3])`` for ``hand`` (a model of :func:`load_mano_asset`) from
    parameters of MANO's own layer as datasets store them (smplx's MANO with
    ``use_pca=False, flat_hand_mean=False``): the finger values are offsets from
    ``hands_mean`` (:func:`read_hands_mean`), ``trans`` is added after skinning about the root
    joint, and a left hand's values are for MANO_LEFT.pkl's frame.

    A left hand here is MANO_LEFT.pkl turned by ``Q`` = :data:`LEFT_FILE_ROTATION`, with the world
    left where it is: each finger rotation conjugates (axis-angle ``a -> Q a``), the root's
    world rotation ``G`` becomes ``G Q`` (it is applied to rest points already turned by Q), and
    the root joint ``J`` of the shape, which the rotation pivots about, moves to ``Q J``, so
    ``trans -> trans + (Q - I) J_here`` keeps every vertex where MANO puts it.
    """
    import torch

    from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

    pose = np.array(pose, np.float64, copy=True)
    pose[:, 3:] += hands_mean
    trans = np.asarray(trans, np.float64)
    if hand.side == "right":
        return pose, trans.copy()
    q = np.diag(LEFT_FILE_ROTATION)
    pose[:, 3:] = (pose[:, 3:].reshape(-1, 15, 3) * q).reshape(-1, 45)
    root = axis_angle_to_matrix(torch.as_tensor(pose[:, :3])) @ torch.as_tensor(LEFT_FILE_ROTATION)
    pose[:, :3] = matrix_to_axis_angle(root).numpy()
    with torch.no_grad():
        root_joint = hand.rest(torch.as_tensor(shape, dtype=hand.dtype), len(shape))[1][:, 0].double().numpy()
    return pose, trans + root_joint * (q - 1.0)


def load_mano_asset(mano_dir: Path, side: str) -> HandAsset:
    """The MANO hand of one side from the user's MANO folder (see the module's notes on frames).

    Without MANO_LEFT.pkl a left hand is the mirrored right one.
    """
    if side not in MANO_FILES:
        raise CgenError(f"{side!r}: the hand side must be 'right' or 'left'")
    mano_dir = Path(mano_dir)
    path = mano_dir / MANO_FILES[side]
    right_path = mano_dir / MANO_FILES["right"]
    if mano_dir.is_file():
        raise CgenError(f"{mano_dir}: is a file; --mano-dir takes the folder that holds {MANO_FILES['right']}")
    if not mano_dir.is_dir():
        raise CgenError(f"{path}: the MANO folder {mano_dir} does not exist")
    if not path.is_file():
        if side == "left" and right_path.is_file():
            left = load_mano_asset(mano_dir, "right").mirrored()
            return dataclasses.replace(left, provenance=f"{right_path}, mirrored into a left hand")
        also = f", nor {right_path.name} to mirror" if side == "left" else ""
        raise CgenError(f"{path}: not found{also} (MANO's model files come with the MANO download "
                        "from mano.is.tue.mpg.de)")

    m = _read_mano(path)
    provenance = str(path)
    if side == "left":
        if _fix_left_shapedirs(m, right_path):
            provenance += ", x sign of shapedirs fixed"
        _rotate_left_file(m)
        provenance += ", turned 180° about y into the z-mirror convention"
    return _build_asset(path, side, m, provenance)
