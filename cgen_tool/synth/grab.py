"""GRAB (Taheri et al., ECCV 2020) read into the tool's training format, for users who have it.

GRAB needs registration and cannot ship or be fetched here, so the shipped model is
trained on synthesised grasps; a user with the data runs ``cgen-tool grab-import`` and
gets one ``.npz`` per object in the synthesis dataset's format (see
:mod:`cgen_tool.synth.store`), which :func:`cgen_tool.learn.maps_build.build_maps_cache` turns into
a maps cache for ``cgen-tool train``.

What is read (GRAB's release layout, as its own loader reads it)::

    GRAB/grab/s1/<object>_<intent>[_n].npz    one motion sequence per file, 120 fps
    GRAB/tools/object_meshes/contact_meshes/<object>.ply
    GRAB/tools/subject_meshes/{male,female}/s1_rhand.ply

Each sequence entry is a 0-d array; the dict-valued ones are object arrays (a pickle).
Keys used (others are ignored)::

    obj_name, sbj_id                     str
    rhand   {'params': {'global_orient' [T,3], 'transl' [T,3], 'fullpose' [T,45],
                        'hand_pose' [T, n_comps]}, 'vtemp': subject hand mesh path}
    object  {'params': {'global_orient' [T,3], 'transl' [T,3]}, 'object_mesh': path}
    contact {'object': [T, n_object_vertices] int}

Assumptions, from GRAB's code (``grab_preprocessing.py``, ``tools/objectmodel.py``,
``tools/utils.py``) where the files themselves do not say:

- Paths inside a sequence are relative to the GRAB root (the folder holding ``grab/``
  and ``tools/``); they are looked up from the sequence's folder upwards.
- Units are metres; frames are GRAB's world frame.
- The right hand is MANO (smplx, ``is_rhand=True``) with ``v_template`` replaced by the
  subject's hand mesh (``vtemp``, 778 vertices), betas zero and ``flat_hand_mean=True``:
  ``fullpose`` is the finger pose itself, MANO's zero pose being the flat hand, as in
  :mod:`cgen_tool.hand.mano`. A ``hand_pose`` of width 45 is used when ``fullpose`` is absent;
  PCA coefficients alone are refused (the components are not read).
- The object is posed with a row-vector product, ``world = v @ R(global_orient) + transl``
  (GRAB's ObjectModel), i.e. the column-vector rotation applied to the mesh is
  ``R(global_orient)^T``; so object coordinates are ``v = R(global_orient) (world - transl)``.
- ``contact['object']`` holds per object vertex 0 (no contact) or the SMPL-X part id that
  touches it; the right hand's ids are 22 (``R_Hand``) and 41-55 (its finger segments).

The conversion, per kept frame (MANO's global rotation turns about the root joint J0,
not the origin: ``x = R_g (x_rest - J0) + J0 + t``):

- the object stays in its mesh's own frame (the canonical pose: no rotation, no shift);
- the hand's global rotation becomes ``R(a_obj) R_g`` and its translation
  ``R(a_obj) (J0' + t - t_obj) - J0``, with ``J0'`` the root joint of GRAB's hand (of the
  subject template) and ``J0`` the root of the hand stored here, so the wrist stays where
  GRAB had it relative to the object;
- the subject template is not in MANO's parameter format: it is replaced by the betas
  that fit it best in MANO's linear shape space (least squares), once per subject; the
  fit's RMS residual is reported (a template made in MANO's shape space fits exactly).

Frames are kept when at least ``min_contact`` object vertices are labelled as touched by
the right hand; of those, one frame in ``stride`` (by frame number) and at most
``max_per_sequence`` per sequence, spread evenly over the sequence. Left-hand frames are
not imported. Output files carry ``hand = "mano"``: their parameters are MANO's
(``pose[48] | betas[S] | trans[3]``), not the built-in hand's, and the maps cache needs
the same MANO model (``build_maps_cache(..., mano_dir=...)``) to turn them into maps.
Direction maps live in the rest axes of the hand that made them, and MANO's differ from
the built-in hand's, so a maps cache holds one kind of hand only, and a model trained on
GRAB's maps is meant to be solved with the MANO hand.

Sequence files are read without ``np.load(allow_pickle=True)``: their pickles go through
an unpickler that resolves only numpy's array classes, so a file can run no code.
"""

from __future__ import annotations

import json
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError, one_line
from cgen_tool.hand.asset import HandAsset
from cgen_tool.core.safe_pickle import RefusedGlobal, read_npy

RIGHT_HAND_CONTACT_IDS = np.array([22, *range(41, 56)])
SUMMARY = "grab_import.json"
FORMAT = "cgen-grab-import/1"
SCORE_NAMES = ("contact_vertices",)

_REQUIRED = {
    "rhand": ("params", "vtemp"),
    "object": ("params", "object_mesh"),
    "contact": ("object",),
}


# -- reading sequence files without running code -------------------------------------------
def read_npz(path: Path) -> dict[str, Any]:
    """All entries of an ``.npz``, 0-d arrays unwrapped (``.item()``), object arrays unpickled safely."""
    out: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            for member in archive.namelist():
                if not member.endswith(".npy"):
                    continue
                with archive.open(member) as handle:
                    array = read_npy(handle)
                array = np.asarray(array)
                out[member[:-4]] = array.item() if array.ndim == 0 else array
    except RefusedGlobal as exc:
        raise CgenError(f"{path}: refusing to unpickle {exc}: a GRAB sequence holds only numpy data") from None
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the file ({exc.strerror or one_line(exc)})") from None
    except Exception as exc:  # not a zip, truncated, bad header, broken pickle
        raise CgenError(f"{path}: not a readable .npz file ({one_line(exc)})") from None
    return out


# -- one sequence --------------------------------------------------------------------------
@dataclass
class GrabSequence:
    """The parts of one GRAB sequence the import uses, checked; arrays float64, ``T`` frames."""

    path: Path
    obj_name: str
    subject: str
    object_mesh: Path
    hand_template: Path
    hand_orient: np.ndarray     # [T, 3] axis-angle, about the hand's root joint
    hand_transl: np.ndarray     # [T, 3]
    hand_pose: np.ndarray       # [T, 45] finger pose, MANO layout (flat hand = 0)
    object_orient: np.ndarray   # [T, 3] axis-angle, applied as v @ R (see module notes)
    object_transl: np.ndarray   # [T, 3]
    contact: np.ndarray         # [T, n_object_vertices] SMPL-X part id touching each vertex

    @property
    def n_frames(self) -> int:
        return len(self.hand_orient)

    @property
    def label(self) -> str:
        """``s1/mug_drink_1``: subject folder and file name, how GRAB users name a sequence."""
        return f"{self.path.parent.name}/{self.path.stem}"


def _resolve(path: Path, relative: str, what: str) -> Path:
    """A path stored in a sequence: relative to the GRAB root, searched from the file upwards."""
    given = Path(relative)
    if given.is_absolute():
        candidates = [given]
    else:
        candidates = [base / given for base in list(path.parents)[:4]]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    where = "" if given.is_absolute() else f" in {path.parent} or the folders above it (the GRAB root)"
    raise CgenError(f"{path}: {what} {relative} not found{where}")


def _entry(path: Path, data: dict[str, Any], key: str, inner: str) -> Any:
    outer = data.get(key)
    if not isinstance(outer, dict):
        missing = "missing" if key not in data else f"not a dict ({type(outer).__name__})"
        raise CgenError(f"{path}: not a GRAB sequence, {key} {missing}")
    if inner not in outer:
        raise CgenError(f"{path}: not a GRAB sequence, missing {key}['{inner}']")
    return outer[inner]


def _param(path: Path, params: Any, owner: str, key: str, width: int | None, frames: int | None) -> np.ndarray:
    if not isinstance(params, dict) or key not in params:
        raise CgenError(f"{path}: not a GRAB sequence, missing {owner}['params']['{key}']")
    try:
        array = np.asarray(params[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise CgenError(f"{path}: {owner}['params']['{key}'] is not numeric") from None
    if array.ndim != 2 or (width is not None and array.shape[1] != width) or (frames is not None and len(array) != frames):
        want = f"[{frames if frames is not None else 'T'}, {width if width is not None else 'n'}]"
        raise CgenError(f"{path}: {owner}['params']['{key}'] has shape {array.shape}, expected {want}")
    if not np.isfinite(array).all():
        raise CgenError(f"{path}: {owner}['params']['{key}'] contains NaN or infinite values")
    return array


def read_sequence(path: Path) -> GrabSequence:
    """One GRAB sequence file, checked; :class:`CgenError` naming the file and key otherwise."""
    path = Path(path)
    data = read_npz(path)
    for key, inner_keys in _REQUIRED.items():
        for inner in inner_keys:
            _entry(path, data, key, inner)
    obj_name = data.get("obj_name")
    if not isinstance(obj_name, str) or not obj_name:
        raise CgenError(f"{path}: not a GRAB sequence, missing obj_name")
    hand, obj = data["rhand"], data["object"]
    orient = _param(path, hand["params"], "rhand", "global_orient", 3, None)
    frames = len(orient)
    transl = _param(path, hand["params"], "rhand", "transl", 3, frames)
    if isinstance(hand["params"], dict) and "fullpose" in hand["params"]:
        pose = _param(path, hand["params"], "rhand", "fullpose", 45, frames)
    else:
        pose = _param(path, hand["params"], "rhand", "hand_pose", None, frames)
        if pose.shape[1] != 45:
            raise CgenError(f"{path}: rhand has no fullpose and its hand_pose holds {pose.shape[1]} PCA "
                            "components, not the 45 axis-angle values needed")
    contact = np.asarray(data["contact"]["object"])
    if contact.ndim != 2 or len(contact) != frames or not np.issubdtype(contact.dtype, np.number):
        raise CgenError(f"{path}: contact['object'] has shape {contact.shape}, expected [{frames}, n_object_vertices]")
    return GrabSequence(
        path=path,
        obj_name=obj_name,
        subject=str(data.get("sbj_id", path.parent.name)),
        object_mesh=_resolve(path, str(obj["object_mesh"]), "object mesh"),
        hand_template=_resolve(path, str(hand["vtemp"]), "hand template"),
        hand_orient=orient,
        hand_transl=transl,
        hand_pose=pose,
        object_orient=_param(path, obj["params"], "object", "global_orient", 3, frames),
        object_transl=_param(path, obj["params"], "object", "transl", 3, frames),
        contact=contact,
    )


# -- frames, shape and frame change ----------------------------------------------------------
def contact_counts(contact: np.ndarray) -> np.ndarray:
    """``[T]`` object vertices touched by the right hand (palm or fingers) in each frame."""
    return np.isin(contact, RIGHT_HAND_CONTACT_IDS).sum(1)


def select_frames(counts: np.ndarray, min_contact: int, stride: int, max_per_sequence: int | None) -> np.ndarray:
    """Frame numbers kept: in contact, on the stride, at most ``max_per_sequence`` spread evenly."""
    frames = np.flatnonzero((counts >= min_contact) & (np.arange(len(counts)) % stride == 0))
    if max_per_sequence is not None and len(frames) > max_per_sequence:
        frames = frames[np.round(np.linspace(0, len(frames) - 1, max_per_sequence)).astype(int)]
    return frames


@dataclass
class ShapeFit:
    """A subject's hand template expressed in the MANO model's shape space."""

    betas: np.ndarray           # [S]
    template_root: np.ndarray   # [3] root joint of the template itself (GRAB's J0')
    fitted_root: np.ndarray     # [3] root joint of the hand with ``betas`` (J0)
    rms_mm: float               # per-vertex RMS of template minus fitted hand, millimetres


def read_template(path: Path) -> np.ndarray:
    """Vertices of a subject's hand mesh, in file order (no merging: order is MANO's)."""
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
    except Exception as exc:
        raise CgenError(f"{path}: cannot read the hand template ({one_line(exc)})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not len(vertices) or not np.isfinite(vertices).all():
        raise CgenError(f"{path}: the hand template has no usable vertices")
    return vertices


def fit_shape(asset: HandAsset, template: np.ndarray, where: Path) -> ShapeFit:
    """Least-squares betas for a template with MANO's vertices (the asset's, before its wrist cap)."""
    space = asset.shape_space
    n = len(template)
    if n not in (len(asset.vertices) - 1, len(asset.vertices)):
        raise CgenError(f"{where}: the hand template has {n} vertices, the MANO model {len(asset.vertices) - 1}")
    dirs = space.shapedirs[:, :n].reshape(len(space.shapedirs), -1).T        # [3n, S]
    betas, *_ = np.linalg.lstsq(dirs, (template - asset.vertices[:n]).reshape(-1), rcond=None)
    offsets = np.einsum("s,svc->vc", betas, space.shapedirs)
    fitted = asset.vertices + offsets
    residual = template - fitted[:n]
    return ShapeFit(
        betas=betas,
        template_root=space.joint_regressor[0, :n] @ template,
        fitted_root=space.joint_regressor[0] @ fitted,
        rms_mm=float(np.sqrt((residual ** 2).sum(1).mean()) * 1000.0),
    )


def to_object_frame(seq: GrabSequence, frames: np.ndarray, fit: ShapeFit) -> np.ndarray:
    """``[K, 48 + S + 3]`` MANO parameters of the hand in the object's own frame (module notes)."""
    r_obj = Rotation.from_rotvec(seq.object_orient[frames]).as_matrix()     # object-from-world rotation
    r_hand = Rotation.from_rotvec(seq.hand_orient[frames]).as_matrix()
    root_world = fit.template_root + seq.hand_transl[frames]
    root = np.einsum("kab,kb->ka", r_obj, root_world - seq.object_transl[frames])
    orient = Rotation.from_matrix(r_obj @ r_hand).as_rotvec()
    betas = np.broadcast_to(fit.betas, (len(frames), len(fit.betas)))
    return np.concatenate([orient, seq.hand_pose[frames], betas, root - fit.fitted_root], 1)


# -- the import ------------------------------------------------------------------------------
@dataclass
class ImportSettings:
    """Which frames become grasps, and how each object is sampled."""

    stride: int = 10                     # one frame in 10: 12 per second of GRAB's 120 fps
    max_per_sequence: int | None = 20    # None: all kept frames
    min_contact: int = 20                # object vertices touched by the right hand
    points: int = 2048
    seed: int = 0

    def __post_init__(self) -> None:
        if self.stride < 1 or self.min_contact < 1 or self.points < 1:
            raise CgenError("stride, min_contact and points must be at least 1")
        if self.max_per_sequence is not None and self.max_per_sequence < 1:
            raise CgenError("max_per_sequence must be at least 1 (or None for all frames)")


@dataclass
class ImportSummary:
    """What an import read and wrote (also written as ``grab_import.json`` in the output)."""

    sequences: int = 0
    frames: int = 0
    grasps: int = 0
    objects: dict[str, int] = field(default_factory=dict)          # name -> grasps
    skipped_sequences: list[str] = field(default_factory=list)     # no frame in right-hand contact
    subjects: dict[str, float] = field(default_factory=dict)       # template -> shape fit RMS (mm)
    files: list[str] = field(default_factory=list)


@dataclass
class _ObjectGrasps:
    mesh_path: Path
    params: list[np.ndarray] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    contact: list[np.ndarray] = field(default_factory=list)
    subjects: list[str] = field(default_factory=list)


def find_sequences(grab_dir: Path) -> list[Path]:
    """The sequence files under a GRAB root, its ``grab/`` folder or one subject's folder."""
    grab_dir = Path(grab_dir)
    if not grab_dir.is_dir():
        raise CgenError(f"{grab_dir}: GRAB folder not found")
    base = grab_dir / "grab" if (grab_dir / "grab").is_dir() else grab_dir
    files = sorted(p for p in base.rglob("*.npz") if not p.name.startswith("."))
    if not files:
        raise CgenError(f"{grab_dir}: no GRAB sequences (grab/s*/*.npz) found")
    return files


def _hand_asset(mano_dir: Path | None) -> HandAsset:
    if mano_dir is None:
        raise CgenError("importing GRAB needs your MANO model: pass the folder holding MANO_RIGHT.pkl")
    from cgen_tool.hand.mano import load_mano_asset

    return load_mano_asset(Path(mano_dir), "right")


def import_grab(grab_dir: Path, mano_dir: Path | None, out_dir: Path, settings: ImportSettings | None = None,
                progress: Callable[[Iterable[Path]], Iterable[Path]] | None = None) -> ImportSummary:
    """Read GRAB's right-hand grasps into ``out_dir``: one ``<object>.npz`` per object (module notes)."""
    from cgen_tool.objects.loading import load_object, sample_surface
    from cgen_tool.synth.store import MANIFEST, file_name, object_seed

    settings = settings or ImportSettings()
    asset = _hand_asset(mano_dir)
    sequences = find_sequences(grab_dir)
    out_dir = Path(out_dir)
    if (out_dir / MANIFEST).exists():
        raise CgenError(f"{out_dir}: holds a synthesis dataset ({MANIFEST}); import GRAB into another folder "
                        "(its MANO grasps cannot share a maps cache with the built-in hand's)")
    out_dir = ensure_writable_dir(out_dir)

    summary = ImportSummary()
    fits: dict[Path, ShapeFit] = {}
    objects: dict[str, _ObjectGrasps] = {}
    for path in (progress or (lambda xs: xs))(sequences):
        seq = read_sequence(path)
        summary.sequences += 1
        summary.frames += seq.n_frames
        counts = contact_counts(seq.contact)
        frames = select_frames(counts, settings.min_contact, settings.stride, settings.max_per_sequence)
        if not len(frames):
            summary.skipped_sequences.append(seq.label)
            continue
        if seq.hand_template not in fits:
            fits[seq.hand_template] = fit_shape(asset, read_template(seq.hand_template), seq.hand_template)
            summary.subjects[str(seq.hand_template)] = round(fits[seq.hand_template].rms_mm, 3)
        grasps = objects.setdefault(seq.obj_name, _ObjectGrasps(seq.object_mesh))
        grasps.params.append(to_object_frame(seq, frames, fits[seq.hand_template]))
        grasps.sources += [f"grab:{seq.label}#{f}" for f in frames]
        grasps.contact.append(counts[frames])
        grasps.subjects += [seq.subject] * len(frames)

    for name, grasps in sorted(objects.items()):
        mesh = load_object(grasps.mesh_path, units="m").mesh
        own_seed = object_seed(settings.seed, name)
        points, normals = sample_surface(mesh, settings.points, seed=own_seed)
        params = np.concatenate(grasps.params).astype(np.float32)
        spec = {"name": name, "kind": "file", "path": str(grasps.mesh_path.resolve()), "units": "m", "source": "grab"}
        target = out_dir / file_name(name)
        with atomic_write(target) as handle:
            np.savez_compressed(
                handle, name=np.array(name), spec=np.array(json.dumps(spec)),
                points=points.astype(np.float32), normals=normals.astype(np.float32), params=params,
                templates=np.array(grasps.sources, dtype=str),
                scores=np.concatenate(grasps.contact).astype(np.float32)[:, None],
                score_names=np.array(SCORE_NAMES), seed=np.array(own_seed),
                hand=np.array("mano"), side=np.array("right"), subjects=np.array(grasps.subjects, dtype=str),
            )
        summary.objects[name] = len(params)
        summary.grasps += len(params)
        summary.files.append(target.name)

    record = {"format": FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "grab_dir": str(Path(grab_dir).resolve()),
              "mano": asset.provenance, "settings": asdict(settings), "summary": asdict(summary),
              "params_layout": f"pose[48] (MANO axis-angle) | betas[{len(asset.shape_space.names)}] | trans[3] (metres)"}
    with atomic_write(out_dir / SUMMARY, "w") as handle:
        json.dump(record, handle, indent=1)
        handle.write("\n")
    return summary
