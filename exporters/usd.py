"""Animation-ready USD stages: the object, skinned hands (UsdSkel) and one animation per grasp.

What a stage holds (the export contract: docs/architecture.md, section 8)::

    /Root                      Xform, the defaultPrim
      Looks/ObjectMaterial     UsdPreviewSurface coloured by the object's displayColor
      Looks/SkinMaterial       UsdPreviewSurface, skin tone
      Object                   Mesh; primvars ``contact`` (float, vertex) and displayColor
      RightHand                SkelRoot with the variant set ``sample``
        RightSkeleton          Skeleton: 16 joints R_wrist, R_wrist/R_index1, ...
        RightAnimation         SkelAnimation: open approach pose -> grasp -> hold
        RightHandMesh          Mesh skinned to RightSkeleton (top-4 weights, UVs, normals)
      LeftHand                 the same with L_ names, when left grasps are exported

Frames and units. Inside the tool everything is in metres and the scene frame is taken
as Y-up. A preset's units and up axis are baked into every authored value by one change
of basis, ``p -> s C p`` for positions and ``R -> C R C^T`` for rotations, with
``s = 1 / metersPerUnit`` and ``C`` the identity for Y-up presets or +90 degrees about X
(+Y becomes +Z) for Z-up ones. No transform sits above the geometry, so every value reads
in the stage's own units, and joint rest frames stay world-aligned (bind rotations are the
identity) in the stage frame as they are in the hand model. Left hands come from the
mirrored hand model, whose joint rotations are proper rotations: no reflection is ever
written as a joint transform (Blender drops such animations).

Timeline. Frame 1 holds the open approach pose (the fingers open, the hand backed off
10 cm against its palm normal), frame ``1 + approach_frames`` the grasp, which is held
for ``hold_frames`` more frames. Joint rotations are slerped and the root translation
lerped, with an ease-in-out timing so the hand settles onto the object.

Samples. Each SkelRoot has a variant set ``sample`` with one variant per grasp of that
side, in input order (``sample_000`` is that side's first grasp, so the k-th right and the
k-th left grasp of a bimanual run share a name). Everything that depends on the sample,
the hand shape's rest points, normals, bind and rest transforms and the animation, is
authored only inside the variants: an opinion outside them would win over every variant.

The stage is composed in memory and written through :func:`cgen_tool.core.atomic.atomic_write`,
so an interrupted export never leaves a partial stage.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt
from scipy.spatial import cKDTree

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.core.hand_layout import JOINT_PARENTS, NUM_JOINTS, PART_NAMES, POSE_DIM
from cgen_tool.core.presets import load_preset
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_quaternion

if TYPE_CHECKING:   # exporters take hand models from their caller and never import the hand layer
    from cgen_tool.hand.model import HandModel

SUFFIXES = (".usda", ".usdc")
START_FRAME = 1                 # Blender's and Maya's first frame
APPROACH_DISTANCE = 0.10        # metres the open hand stands back from the grasp
MAX_INFLUENCES = 4              # joints per vertex, what every DCC's skinning takes
SIDE_PREFIX = {"right": "R", "left": "L"}
OBJECT_GREY = (0.7, 0.7, 0.7)
CONTACT_RED = (0.85, 0.1, 0.1)
SKIN_TONE = (0.80, 0.58, 0.47)
# +90 degrees about X: the internal +Y (up) becomes +Z.
_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

HandSource = Callable[[str], "HandModel"] | Mapping[str, "HandModel"]


# -- settings -----------------------------------------------------------------------------


# What an export target may ask for: a micrometre to a kilometre per unit (a stage in units of
# 1e-300 m overflows every point to infinity), and timelines a DCC can scrub (a billion
# approach frames is a file that never finishes).
METERS_PER_UNIT_RANGE = (1e-6, 1e3)
MAX_FPS = 1000.0
MAX_FRAMES = 10_000


@dataclass(frozen=True)
class ExportSettings:
    """A resolved export target: units, up axis and timeline."""

    up_axis: str            # "Y" or "Z"
    meters_per_unit: float
    fps: float
    approach_frames: int
    hold_frames: int

    @property
    def basis(self) -> np.ndarray:
        """``C``: internal (Y-up) axes to stage axes."""
        return _Y_TO_Z if self.up_axis == "Z" else np.eye(3)

    @property
    def end_frame(self) -> int:
        return START_FRAME + self.approach_frames + self.hold_frames

    def positions(self, points: np.ndarray) -> np.ndarray:
        """Internal metres -> stage units and axes."""
        return np.asarray(points, np.float64) @ self.basis.T / self.meters_per_unit

    def directions(self, vectors: np.ndarray) -> np.ndarray:
        """Unit vectors (normals) -> stage axes; no scaling."""
        return np.asarray(vectors, np.float64) @ self.basis.T

    def quaternions(self, quats: np.ndarray) -> np.ndarray:
        """``[..., 4]`` (w, x, y, z) of R -> those of ``C R C^T``: the vector part turns with C."""
        return np.concatenate([quats[..., :1], quats[..., 1:] @ self.basis.T], -1)


def resolve_settings(preset: str | Mapping[str, Any], fps: float | None = None,
                     approach_frames: int | None = None, hold_frames: int | None = None) -> ExportSettings:
    """A named preset (``presets/export/<name>.json``) or a dict, with explicit overrides.

    Raises :class:`CgenError` for an unknown preset or a value no DCC could read.
    """
    spec = load_preset("export", preset) if isinstance(preset, str) else dict(preset)
    source = f"export preset '{preset}'" if isinstance(preset, str) else "export settings"
    try:
        settings = ExportSettings(
            up_axis=str(spec["upAxis"]).upper(),
            meters_per_unit=float(spec["metersPerUnit"]),
            fps=float(spec.get("fps", 24) if fps is None else fps),
            approach_frames=int(spec.get("approach_frames", 24) if approach_frames is None else approach_frames),
            hold_frames=int(spec.get("hold_frames", 12) if hold_frames is None else hold_frames),
        )
    except KeyError as exc:
        raise CgenError(f"{source}: missing {exc.args[0]!r}") from exc
    except (TypeError, ValueError) as exc:
        raise CgenError(f"{source}: {exc}") from exc
    if settings.up_axis not in ("Y", "Z"):
        raise CgenError(f"{source}: upAxis must be 'Y' or 'Z', got {settings.up_axis!r}")
    low, high = METERS_PER_UNIT_RANGE
    if not (np.isfinite(settings.meters_per_unit) and low <= settings.meters_per_unit <= high):
        raise CgenError(f"{source}: metersPerUnit must be a number from {low:g} to {high:g}")
    if not (np.isfinite(settings.fps) and 0 < settings.fps <= MAX_FPS):
        raise CgenError(f"{source}: fps must be a number above 0 and at most {MAX_FPS:g}")
    if not (1 <= settings.approach_frames <= MAX_FRAMES and 0 <= settings.hold_frames <= MAX_FRAMES):
        raise CgenError(f"{source}: approach_frames must be 1 to {MAX_FRAMES} and hold_frames 0 to {MAX_FRAMES}")
    return settings


# -- hand data ----------------------------------------------------------------------------


def joint_names(side: str) -> list[str]:
    """Unique leaf names per joint, e.g. ``R_wrist``, ``R_index1`` (Blender names bones by leaf)."""
    prefix = SIDE_PREFIX[side]
    return [f"{prefix}_{'wrist' if j == 0 else PART_NAMES[j]}" for j in range(NUM_JOINTS)]


def joint_paths(side: str) -> list[str]:
    """UsdSkel joint paths from the kinematic tree: ``R_wrist/R_index1/R_index2``, ..."""
    names, paths = joint_names(side), []
    for j, parent in enumerate(JOINT_PARENTS):
        paths.append(names[j] if parent < 0 else f"{paths[parent]}/{names[j]}")
    return paths


@dataclass(frozen=True)
class HandSample:
    """One grasp reduced to what the stage needs, still in internal metres and axes."""

    rest_vertices: np.ndarray   # [V, 3] rest geometry of the grasp's hand shape
    rest_joints: np.ndarray     # [16, 3]
    open_rotations: np.ndarray  # [16, 4] local joint quaternions (w, x, y, z) of the approach pose
    grasp_rotations: np.ndarray # [16, 4] ... of the grasp
    open_root: np.ndarray       # [3] root joint (wrist) position of the approach pose
    grasp_root: np.ndarray      # [3] ... of the grasp


def _quaternions(pose: np.ndarray) -> np.ndarray:
    """``[48]`` MANO-layout axis-angle -> ``[16, 4]`` local quaternions (w, x, y, z)."""
    rotations = axis_angle_to_matrix(torch.as_tensor(pose, dtype=torch.float64).reshape(NUM_JOINTS, 3))
    return matrix_to_quaternion(rotations).numpy()


def palm_normal(hand: HandModel) -> np.ndarray:
    """Unit vector out of the palm at rest: the mean palmar axis of the four knuckles.

    Taken from the anatomical joint frames rather than a cross product of joint positions,
    so the mirrored left hand gets its own (reflected) normal without a sign rule.
    """
    axes = hand.asset.joint_frames[[1, 4, 7, 10], :, 2].mean(0)
    return axes / np.linalg.norm(axes)


def hand_sample(grasp: Grasp, hand: HandModel, open_pose: np.ndarray) -> HandSample:
    """Rest geometry and the key poses of one grasp (approach: same wrist rotation, backed off)."""
    shape = torch.as_tensor(grasp.shape, dtype=hand.dtype)[None]
    rest_vertices, rest_joints = (t[0].double().numpy() for t in hand.rest(shape))
    grasp_q = _quaternions(grasp.pose)
    open_q = _quaternions(np.concatenate([grasp.pose[:3], open_pose[3:]]))
    grasp_root = rest_joints[0] + grasp.trans
    global_rotation = axis_angle_to_matrix(torch.as_tensor(grasp.pose[:3], dtype=torch.float64)).numpy()
    open_root = grasp_root - APPROACH_DISTANCE * (global_rotation @ palm_normal(hand))
    return HandSample(rest_vertices, rest_joints, open_q, grasp_q, open_root, grasp_root)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions ``[N, 4]``, along the short arc."""
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-6
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(near, 1.0, sin))
    w1 = np.where(near, t, np.sin(t * theta) / np.where(near, 1.0, sin))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _ease(t: float) -> float:
    """Smoothstep: the hand starts and lands gently instead of at constant speed."""
    return t * t * (3.0 - 2.0 * t)


def animation_frames(sample: HandSample, settings: ExportSettings) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``(frame, local quaternions [16, 4], root position [3])`` per frame, internal frame."""
    frames = []
    for k in range(settings.approach_frames + settings.hold_frames + 1):
        t = _ease(min(k / settings.approach_frames, 1.0))
        rotations = _slerp(sample.open_rotations, sample.grasp_rotations, t)
        root = (1.0 - t) * sample.open_root + t * sample.grasp_root
        frames.append((START_FRAME + k, rotations, root))
    return frames


def top_influences(weights: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """``[V, 16]`` weights -> (indices, weights) ``[V, k]`` of the k largest, renormalised."""
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(weights, order, 1)
    top = top / top.sum(1, keepdims=True)
    return order.astype(np.int32), top


# -- authoring helpers --------------------------------------------------------------------


def _vec3f(array: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(array, dtype=np.float32))


def _extent(points: np.ndarray) -> Vt.Vec3fArray:
    return _vec3f(np.stack([points.min(0), points.max(0)]))


def _translation_matrices(translations: np.ndarray) -> Vt.Matrix4dArray:
    """Pure translations as USD's row-vector matrices (translation in the last row)."""
    return Vt.Matrix4dArray([Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, t))) for t in translations])


def _quatf(quats: np.ndarray) -> Vt.QuatfArray:
    return Vt.QuatfArray([Gf.Quatf(float(q[0]), Gf.Vec3f(*map(float, q[1:]))) for q in quats])


def _define_triangles(stage: Usd.Stage, path: str, faces: np.ndarray) -> UsdGeom.Mesh:
    """A triangle mesh's topology; ``subdivisionScheme = none`` so DCCs do not smooth it."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32).reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    return mesh


def _preview_material(stage: Usd.Stage, path: str, roughness: float) -> tuple[UsdShade.Material, UsdShade.Shader]:
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(roughness)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    return material, surface


def _object_material(stage: Usd.Stage) -> UsdShade.Material:
    """Diffuse colour read from the mesh's displayColor, so the contact map shows in renders."""
    material, surface = _preview_material(stage, "/Root/Looks/ObjectMaterial", roughness=0.6)
    reader = UsdShade.Shader.Define(stage, "/Root/Looks/ObjectMaterial/DisplayColor")
    reader.CreateIdAttr("UsdPrimvarReader_float3")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
    reader.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(*OBJECT_GREY))
    reader.CreateOutput("result", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(reader.ConnectableAPI(), "result")
    return material


def _skin_material(stage: Usd.Stage) -> UsdShade.Material:
    material, surface = _preview_material(stage, "/Root/Looks/SkinMaterial", roughness=0.55)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*SKIN_TONE))
    return material


def _bind_material(prim: Usd.Prim, material: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


# -- the object ---------------------------------------------------------------------------


def object_contact(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """The first grasp's contact map moved onto the object's vertices (nearest sampled point)."""
    maps = next((g.maps for g in grasps if g.maps is not None), None)
    if maps is None:
        return None
    _, nearest = cKDTree(np.asarray(maps.points, np.float64)).query(np.asarray(obj.vertices, np.float64))
    return np.clip(np.asarray(maps.contact, np.float64)[nearest], 0.0, 1.0)


def _author_object(stage: Usd.Stage, obj: ObjectMesh, grasps: Sequence[Grasp], settings: ExportSettings) -> None:
    mesh = _define_triangles(stage, "/Root/Object", np.asarray(obj.faces))
    points = settings.positions(obj.vertices)
    mesh.CreatePointsAttr(_vec3f(points))
    mesh.CreateExtentAttr(_extent(points))
    mesh.GetPrim().SetCustomDataByKey("cgen:name", obj.name)
    if obj.source:
        mesh.GetPrim().SetCustomDataByKey("cgen:source", obj.source)
    primvars = UsdGeom.PrimvarsAPI(mesh)
    contact = object_contact(obj, grasps)
    if contact is None:
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*OBJECT_GREY)]))
    else:
        primvars.CreatePrimvar("contact", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(
            Vt.FloatArray.FromNumpy(contact.astype(np.float32)))
        colors = (1.0 - contact[:, None]) * np.array(OBJECT_GREY) + contact[:, None] * np.array(CONTACT_RED)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f(colors))
    _bind_material(mesh.GetPrim(), _object_material(stage))


# -- hands --------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandPrims:
    root: UsdSkel.Root
    skeleton: UsdSkel.Skeleton
    animation: UsdSkel.Animation
    mesh: UsdGeom.Mesh


def _author_hand_constants(stage: Usd.Stage, side: str, hand: HandModel, skin: UsdShade.Material) -> HandPrims:
    """What every sample of one side shares: joints, topology, UVs, weights, bindings."""
    title = side.capitalize()
    base = f"/Root/{title}Hand"
    root = UsdSkel.Root.Define(stage, base)
    skeleton = UsdSkel.Skeleton.Define(stage, f"{base}/{title}Skeleton")
    animation = UsdSkel.Animation.Define(stage, f"{base}/{title}Animation")
    paths = Vt.TokenArray(joint_paths(side))
    skeleton.CreateJointsAttr(paths)
    skeleton.CreateJointNamesAttr(Vt.TokenArray(joint_names(side)))
    animation.CreateJointsAttr(paths)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])

    asset = hand.asset
    mesh = _define_triangles(stage, f"{base}/{title}HandMesh", asset.faces)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    if asset.uv is not None and asset.face_uv is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(asset.uv, np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(np.ascontiguousarray(asset.face_uv, np.int32).reshape(-1)))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    indices, weights = top_influences(np.asarray(asset.weights, np.float64))
    binding.CreateJointIndicesPrimvar(False, MAX_INFLUENCES).Set(Vt.IntArray.FromNumpy(indices.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, MAX_INFLUENCES).Set(Vt.FloatArray.FromNumpy(weights.reshape(-1).astype(np.float32)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    _bind_material(mesh.GetPrim(), skin)
    return HandPrims(root, skeleton, animation, mesh)


def _author_sample(prims: HandPrims, hand: HandModel, sample: HandSample, settings: ExportSettings) -> None:
    """Everything one sample decides; called inside that sample's variant edit context."""
    joints = settings.positions(sample.rest_joints)
    parents = np.array([max(p, 0) for p in JOINT_PARENTS])
    offsets = joints - np.where(np.array(JOINT_PARENTS)[:, None] < 0, 0.0, joints[parents])
    prims.skeleton.CreateBindTransformsAttr(_translation_matrices(joints))   # world space, identity rotations
    prims.skeleton.CreateRestTransformsAttr(_translation_matrices(offsets))  # local: offset to the parent

    points = settings.positions(sample.rest_vertices)
    prims.mesh.CreatePointsAttr(_vec3f(points))
    prims.mesh.CreateExtentAttr(_extent(points))
    normals = settings.directions(vertex_normals(sample.rest_vertices, np.asarray(hand.asset.faces)))
    prims.mesh.CreateNormalsAttr(_vec3f(normals))
    prims.mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)

    translations_attr = prims.animation.CreateTranslationsAttr()
    rotations_attr = prims.animation.CreateRotationsAttr()
    scales_attr = prims.animation.CreateScalesAttr()
    unit_scales = Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * NUM_JOINTS)
    for frame, rotations, root in animation_frames(sample, settings):
        translations = offsets.copy()
        translations[0] = settings.positions(root)
        translations_attr.Set(_vec3f(translations), frame)
        rotations_attr.Set(_quatf(settings.quaternions(rotations)), frame)
        scales_attr.Set(unit_scales, frame)


def variant_name(index: int) -> str:
    return f"sample_{index:03d}"


def _author_hand(stage: Usd.Stage, side: str, grasps: Sequence[Grasp], hand: HandModel, skin: UsdShade.Material,
                 settings: ExportSettings, open_pose: np.ndarray) -> None:
    prims = _author_hand_constants(stage, side, hand, skin)
    variants = prims.root.GetPrim().GetVariantSets().AddVariantSet("sample")
    for index, grasp in enumerate(grasps):
        name = variant_name(index)
        variants.AddVariant(name)
        variants.SetVariantSelection(name)
        with variants.GetVariantEditContext():
            _author_sample(prims, hand, hand_sample(grasp, hand, open_pose), settings)
    variants.SetVariantSelection(variant_name(0))


# -- inputs -------------------------------------------------------------------------------


def _hand_lookup(hand_for: HandSource) -> Callable[[str], HandModel]:
    if isinstance(hand_for, Mapping):
        def lookup(side: str) -> HandModel:
            if side not in hand_for:
                raise CgenError(f"no hand model given for the {side} hand")
            return hand_for[side]
        return lookup
    return hand_for


def _check_open_pose(open_pose: np.ndarray | None) -> np.ndarray:
    if open_pose is None:
        return np.zeros(POSE_DIM)
    values = np.asarray(open_pose, np.float64).reshape(-1)
    if values.size != POSE_DIM or not np.isfinite(values).all():
        raise CgenError(f"open_pose must hold {POSE_DIM} finite values (MANO layout)")
    return values


def _format_for(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise CgenError(f"{path}: unsupported USD format {path.suffix or '(no suffix)'!r}; use .usda or .usdc")
    return suffix[1:]


# -- the stage ----------------------------------------------------------------------------


def build_stage(obj: ObjectMesh, grasps: Sequence[Grasp], hand_for: HandSource, settings: ExportSettings,
                open_pose: np.ndarray | None = None) -> Usd.Stage:
    """The whole stage, in memory. ``open_pose`` ``[48]``: its finger joints give the approach
    pose (None: the rest pose, fingers open); the wrist rotation always comes from the grasp."""
    lookup = _hand_lookup(hand_for)
    open_values = _check_open_pose(open_pose)
    by_side: dict[str, list[Grasp]] = {}
    for index, grasp in enumerate(grasps):
        if grasp.side not in SIDE_PREFIX:
            raise CgenError(f"grasp {index}: side must be 'right' or 'left', got {grasp.side!r}")
        lookup(grasp.side).check_fits(grasp, f"grasp {index}")
        by_side.setdefault(grasp.side, []).append(grasp)

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if settings.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, settings.meters_per_unit)
    stage.SetStartTimeCode(START_FRAME)
    stage.SetEndTimeCode(settings.end_frame)
    stage.SetTimeCodesPerSecond(settings.fps)
    stage.SetFramesPerSecond(settings.fps)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.Scope.Define(stage, "/Root/Looks")

    _author_object(stage, obj, grasps, settings)
    if by_side:
        skin = _skin_material(stage)
        for side in ("right", "left"):
            if side in by_side:
                _author_hand(stage, side, by_side[side], lookup(side), skin, settings, open_values)
    return stage


def _stage_bytes(stage: Usd.Stage, fmt: str) -> bytes:
    """The serialised root layer. Crate files can only be written by path with a ``.usdc``
    name, so those go through a private scratch folder that never sits beside the target."""
    layer = stage.GetRootLayer()
    if fmt == "usda":
        return layer.ExportToString().encode("utf-8")
    with tempfile.TemporaryDirectory(prefix="cgen-usd-") as scratch:
        scratch_path = os.path.join(scratch, "stage.usdc")
        if not layer.Export(scratch_path):
            raise CgenError("USD could not serialise the stage as .usdc")
        return Path(scratch_path).read_bytes()


def export_stage(path: str | os.PathLike, obj: ObjectMesh, grasps: Sequence[Grasp], hand_for: HandSource,
                 preset: str | Mapping[str, Any] = "blender", fps: float | None = None,
                 approach_frames: int | None = None, hold_frames: int | None = None,
                 open_pose: np.ndarray | None = None) -> Path:
    """Write the stage for ``obj`` and ``grasps`` to ``path`` (``.usda`` or ``.usdc``).

    ``hand_for`` maps a side (``"right"``/``"left"``) to its :class:`HandModel`, as a
    callable or a dict. ``preset`` names ``presets/export/<name>.json`` or is a dict with
    the same keys; ``fps``, ``approach_frames`` and ``hold_frames`` override the preset's
    values when given (the shipped presets say 24, 24, 12). Every input is checked before
    anything is written; problems raise :class:`CgenError` and leave no file behind.
    """
    path = Path(path)
    fmt = _format_for(path)
    settings = resolve_settings(preset, fps, approach_frames, hold_frames)
    ensure_writable_dir(path.parent)
    data = _stage_bytes(build_stage(obj, grasps, hand_for, settings, open_pose), fmt)
    with atomic_write(path) as handle:
        handle.write(data)
    return path
