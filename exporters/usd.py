"""Animation-ready USD stages: the object, rigged and skinned hands (UsdSkel), one animation per sample.

What an export writes (the export contract: docs/architecture.md, section 8)::

    stage.usda                      the stage; customLayerData "cgen" records the tool, model,
                                    seed, settings and up axis
      /Root                         Xform, kind assembly, the defaultPrim; variant set "sample"
        Looks/SkinMaterial          UsdPreviewSurface, skin tone
        <object>                    kind component, a reference to the object's own layer
        RightHand                   SkelRoot, kind component, with an extent per sample
          RightSkeleton             21 joints (16 + 5 fingertips), frames along the bones,
                                    names from a naming preset (exporters.rig)
          RightAnimation            SkelAnimation: open approach -> grasp (-> lift) -> hold
          RightHandMesh             Mesh skinned to RightSkeleton (top-4 weights, UVs, normals)
        LeftHand                    the same for left samples
    <object>.usda                   the object's layer: /<object> (kind component) holding the
                                    mesh "Geom" (primvars contact and displayColor) and its material
    shot.usda, samples/sample_NNN.usda
                                    optional: small stages over the main one, each selecting
                                    one sample (for DCCs that cannot switch variants)

Frames and units. Inside the tool everything is in metres and the scene frame is Y-up. A
preset's units and up axis are baked into every authored value by one change of basis,
``p -> s C p`` for positions and ``R -> C R`` for a joint's frame, with
``s = 1 / metersPerUnit`` and ``C`` the identity for Y-up presets or +90 degrees about X
(+Y becomes +Z) for Z-up ones. The rig's joint-local rotations do not depend on ``C``
(``B_p^T R_j B_j`` is the same in any axes), only the root's does. No transform sits above
the geometry, so every value reads in the stage's own units. Left hands come from the
mirrored hand model, whose joint frames are proper rotations: no reflection is ever
written as a joint transform (Blender drops such animations).

Timeline. Frame 1 holds the open approach pose (the fingers open, the hand backed off
10 cm against its palm normal), frame ``1 + approach_frames`` the grasp; with
``lift_frames`` the hand then lifts the object 10 cm along the up axis (the object's
transform follows the hand, as if parented to it), and the last pose is held for
``hold_frames``. Joint rotations are slerped and positions lerped with an ease-in-out
timing. Only frames where something moves get a time sample: USD and DCCs hold the last one.

Samples. ``/Root`` has one variant set ``sample`` with one variant per grasp in input order
(``sample_003`` is the fourth grasp, whichever its side, the numbering of ``hand_003.obj``
and grasps.json). A variant holds what its sample decides: its hand's animation and extent,
the other hand's prim switched off, and, only when samples of a side differ in hand shape,
that shape's rest points, normals and joints. What all samples share is authored once
outside the variants; a property is authored in one of the two places, never both (an
opinion outside would win over every variant).

Each file is composed in memory and written through
:func:`cgen_tool.core.atomic.atomic_write`; nothing is written until every layer serialised.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdShade, UsdSkel, Vt
from scipy.spatial import cKDTree

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.hand_layout import NUM_JOINTS, POSE_DIM
from cgen_tool.core.presets import load_preset
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_axis_angle
from exporters.rig import DEFAULT_NAMING, Rig, build_rig, joint_names, joint_paths

if TYPE_CHECKING:   # exporters take hand models from their caller and never import the hand layer
    from cgen_tool.hand.model import HandModel

SUFFIXES = (".usda", ".usdc")
START_FRAME = 1                 # Blender's and Maya's first frame
APPROACH_DISTANCE = 0.10        # metres the open hand stands back from the grasp
LIFT_DISTANCE = 0.10            # metres hand and object rise over the lift
MAX_INFLUENCES = 4              # joints per vertex, what every DCC's skinning takes
SIDE_TITLE = {"right": "Right", "left": "Left"}
OBJECT_GREY = (0.7, 0.7, 0.7)
CONTACT_RED = (0.85, 0.1, 0.1)
SKIN_TONE = (0.80, 0.58, 0.47)
UP = np.array([0.0, 1.0, 0.0])  # the tool's up axis
# Precision of what the stage stores for the hands.
LENGTH_QUANTUM_M = 1e-5         # positions: 0.01 mm
ROTATION_DECIMALS = 6           # quaternion components: about a micro-radian
NORMAL_DECIMALS = 4
SAMPLES_FOLDER = "samples"
SHOT_FILE = "shot.usda"
# +90 degrees about X: the internal +Y (up) becomes +Z.
_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_RESERVED_PRIMS = {"Looks", "RightHand", "LeftHand"}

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
    """A resolved export target: units, up axis, timeline and joint names."""

    up_axis: str            # "Y" or "Z"
    meters_per_unit: float
    fps: float
    approach_frames: int
    hold_frames: int
    lift_frames: int = 0    # 0: no lift
    naming: str = DEFAULT_NAMING

    @property
    def basis(self) -> np.ndarray:
        """``C``: internal (Y-up) axes to stage axes."""
        return _Y_TO_Z if self.up_axis == "Z" else np.eye(3)

    @property
    def arrival_frame(self) -> int:
        return START_FRAME + self.approach_frames

    @property
    def end_frame(self) -> int:
        return self.arrival_frame + self.lift_frames + self.hold_frames

    def positions(self, points: np.ndarray) -> np.ndarray:
        """Internal metres -> stage units and axes."""
        return np.asarray(points, np.float64) @ self.basis.T / self.meters_per_unit

    def rounded(self, values: np.ndarray) -> np.ndarray:
        """Stage lengths to ``LENGTH_QUANTUM_M``: a hundredth of a millimetre, far below what
        anyone sees, and a text stage a third the size of one with every float32 digit."""
        decimals = max(0, int(np.ceil(-np.log10(LENGTH_QUANTUM_M / self.meters_per_unit))))
        return np.round(values, decimals)

    def directions(self, vectors: np.ndarray) -> np.ndarray:
        """Unit vectors (normals) -> stage axes; no scaling."""
        return np.asarray(vectors, np.float64) @ self.basis.T


def resolve_settings(preset: str | Mapping[str, Any], fps: float | None = None,
                     approach_frames: int | None = None, hold_frames: int | None = None,
                     lift_frames: int | None = None, naming: str | None = None) -> ExportSettings:
    """A named preset (``presets/export/<name>.json``) or a dict, with explicit overrides.

    Raises :class:`CgenError` for an unknown preset or naming, or a value no DCC could read.
    """
    spec = load_preset("export", preset) if isinstance(preset, str) else dict(preset)
    source = f"export preset '{preset}'" if isinstance(preset, str) else "export settings"

    def pick(key: str, given: Any, default: Any) -> Any:
        return spec.get(key, default) if given is None else given

    try:
        settings = ExportSettings(
            up_axis=str(spec["upAxis"]).upper(),
            meters_per_unit=float(spec["metersPerUnit"]),
            fps=float(pick("fps", fps, 24)),
            approach_frames=int(pick("approach_frames", approach_frames, 24)),
            hold_frames=int(pick("hold_frames", hold_frames, 12)),
            lift_frames=int(pick("lift_frames", lift_frames, 0)),
            naming=str(pick("joint_names", naming, DEFAULT_NAMING)),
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
    if not (1 <= settings.approach_frames <= MAX_FRAMES and 0 <= settings.hold_frames <= MAX_FRAMES
            and 0 <= settings.lift_frames <= MAX_FRAMES):
        raise CgenError(f"{source}: approach_frames must be 1 to {MAX_FRAMES}, and hold_frames and "
                        f"lift_frames 0 to {MAX_FRAMES}")
    joint_names("right", settings.naming)   # an unknown or broken naming preset fails here
    return settings


def blender_scale_warning(settings: ExportSettings, preset: str | Mapping[str, Any]) -> str | None:
    """The line to show when a stage in other units than metres is meant for Blender, whose
    4.2 importer ignores metersPerUnit (a centimetre stage arrives 100 times too large)."""
    if settings.meters_per_unit == 1.0:
        return None
    name = preset if isinstance(preset, str) else "custom"
    return (f"export preset '{name}' writes {settings.meters_per_unit:g} m per unit: Blender's USD importer "
            f"ignores that, so import it into Blender with Scale {settings.meters_per_unit:g} "
            f"(or export with --export-preset blender)")


# -- one sample ---------------------------------------------------------------------------


@dataclass(frozen=True)
class HandSample:
    """One grasp's animation, still in internal metres and axes."""

    shape: np.ndarray           # [S] the grasp's hand shape
    rig: Rig                    # its skeleton
    rest_vertices: np.ndarray   # [V, 3] rest geometry of that shape
    frames: np.ndarray          # [K] the time codes that get a sample
    rotations: np.ndarray       # [K, 16, 3, 3] MANO local rotations per keyed frame
    roots: np.ndarray           # [K, 3] the wrist joint's position per keyed frame


def _matrices(pose: np.ndarray) -> np.ndarray:
    """``[..., 48]`` MANO-layout axis-angle -> ``[..., 16, 3, 3]`` local rotations."""
    values = torch.as_tensor(pose, dtype=torch.float64)
    return axis_angle_to_matrix(values.reshape(*values.shape[:-1], NUM_JOINTS, 3)).numpy()


def _quaternions(matrices: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` -> ``[..., 4]`` unit quaternions (w, x, y, z)."""
    return matrix_to_quaternion(torch.as_tensor(matrices, dtype=torch.float64)).numpy()


def palm_normal(hand: HandModel) -> np.ndarray:
    """Unit vector out of the palm at rest: the mean palmar axis of the four knuckles.

    Taken from the anatomical joint frames rather than a cross product of joint positions,
    so the mirrored left hand gets its own (reflected) normal without a sign rule.
    """
    axes = hand.asset.joint_frames[[1, 4, 7, 10], :, 2].mean(0)
    return axes / np.linalg.norm(axes)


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


def lift_offsets(settings: ExportSettings) -> np.ndarray:
    """``[K, 3]`` how far hand and object have risen at each keyed frame (internal metres)."""
    approach = np.zeros((settings.approach_frames + 1, 3))
    lift = [_ease(k / settings.lift_frames) * LIFT_DISTANCE * UP for k in range(1, settings.lift_frames + 1)]
    return np.concatenate([approach, np.reshape(lift, (-1, 3))])


def keyed_frames(settings: ExportSettings) -> np.ndarray:
    """The time codes that get a sample: the approach and the lift (the hold repeats the last)."""
    return START_FRAME + np.arange(settings.approach_frames + settings.lift_frames + 1)


def hand_sample(grasp: Grasp, hand: HandModel, open_pose: np.ndarray, settings: ExportSettings) -> HandSample:
    """The rig of the grasp's hand shape and its keyed poses: open (the grasp's wrist rotation,
    backed off against the palm) eased into the grasp, then lifted."""
    shape = torch.as_tensor(grasp.shape, dtype=hand.dtype)[None]
    rest_vertices, rest_joints = (t[0].double().numpy() for t in hand.rest(shape))
    rig = build_rig(rest_joints, rest_vertices[hand.asset.tip_vertices], hand.asset.joint_frames)
    grasp_rotations = _matrices(grasp.pose)
    grasp_q = _quaternions(grasp_rotations)
    open_q = _quaternions(_matrices(np.concatenate([grasp.pose[:3], open_pose[3:]])))
    grasp_root = rest_joints[0] + grasp.trans
    open_root = grasp_root - APPROACH_DISTANCE * (grasp_rotations[0] @ palm_normal(hand))
    steps = [_ease(k / settings.approach_frames) for k in range(settings.approach_frames + 1)]
    quats = np.stack([_slerp(open_q, grasp_q, t) for t in steps] + [grasp_q] * settings.lift_frames)
    roots = np.stack([(1.0 - t) * open_root + t * grasp_root for t in steps] + [grasp_root] * settings.lift_frames)
    rotations = axis_angle_to_matrix(quaternion_to_axis_angle(torch.as_tensor(quats))).numpy()
    return HandSample(np.asarray(grasp.shape, np.float64), rig, rest_vertices, keyed_frames(settings), rotations, roots + lift_offsets(settings))


def sample_vertices(sample: HandSample, hand: HandModel) -> np.ndarray:
    """``[K, V, 3]`` the skinned hand at every keyed frame (internal metres): what bounds it."""
    pose = quaternion_to_axis_angle(matrix_to_quaternion(torch.as_tensor(sample.rotations)))
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype)  # noqa: E731
    with torch.no_grad():
        posed = hand.skin(t(pose.reshape(len(sample.frames), -1)), t(sample.shape)[None],
                          t(sample.roots - sample.rig.positions[0]))
    return posed.vertices.double().numpy()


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
    points = np.asarray(points).reshape(-1, 3)
    return _vec3f(np.stack([points.min(0), points.max(0)]))


def _matrices4(rotations: np.ndarray, translations: np.ndarray) -> Vt.Matrix4dArray:
    """Column-vector rotations ``[N, 3, 3]`` and translations ``[N, 3]`` as USD's row-vector
    matrices (the transposed rotation, the translation in the last row)."""
    matrices = np.tile(np.eye(4), (len(rotations), 1, 1))
    matrices[:, :3, :3] = np.swapaxes(rotations, -1, -2)
    matrices[:, 3, :3] = translations
    return Vt.Matrix4dArray.FromNumpy(matrices)


def _quatf(rotations: np.ndarray) -> Vt.QuatfArray:
    """Column-vector rotations ``[N, 3, 3]`` as quaternions, what SkelAnimation holds, to
    ``ROTATION_DECIMALS`` (a micro-radian)."""
    quats = np.round(_quaternions(rotations), ROTATION_DECIMALS)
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


def _bind_material(prim: Usd.Prim, material: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def _new_stage(settings: ExportSettings, layer: Sdf.Layer) -> Usd.Stage:
    """A stage in memory on ``layer`` (which the caller keeps: a stage's own root layer dies
    with it) with the target's axes and units."""
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if settings.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, settings.meters_per_unit)
    return stage


def _set_timeline(layer: Sdf.Layer, settings: ExportSettings) -> None:
    layer.startTimeCode = START_FRAME
    layer.endTimeCode = settings.end_frame
    layer.timeCodesPerSecond = settings.fps
    layer.framesPerSecond = settings.fps


def _layer_value(value: Any) -> Any:
    """A plain value as something customLayerData holds (USD has no mixed-type lists)."""
    if isinstance(value, Mapping):
        return {str(k): _layer_value(v) for k, v in value.items()}
    if isinstance(value, (bool, int, float, str)):
        return value
    if value is None:
        return ""
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return Vt.StringArray(list(value))
    return json.dumps(value, default=str)


# -- the object's layer -------------------------------------------------------------------


def object_contact(obj: ObjectMesh, grasps: Sequence[Grasp]) -> np.ndarray | None:
    """The first grasp's contact map moved onto the object's vertices (nearest sampled point)."""
    maps = next((g.maps for g in grasps if g.maps is not None), None)
    if maps is None:
        return None
    _, nearest = cKDTree(np.asarray(maps.points, np.float64)).query(np.asarray(obj.vertices, np.float64))
    return np.clip(np.asarray(maps.contact, np.float64)[nearest], 0.0, 1.0)


def object_prim_name(obj: ObjectMesh) -> str:
    """The object's prim (and layer) name: its own name made a valid identifier."""
    name = Tf.MakeValidIdentifier(obj.name or "object")
    return f"{name}_object" if name in _RESERVED_PRIMS else name


def _object_material(stage: Usd.Stage, path: str) -> UsdShade.Material:
    """Diffuse colour read from the mesh's displayColor, so the contact map shows in renders."""
    material, surface = _preview_material(stage, path, roughness=0.6)
    reader = UsdShade.Shader.Define(stage, f"{path}/DisplayColor")
    reader.CreateIdAttr("UsdPrimvarReader_float3")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
    reader.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(*OBJECT_GREY))
    reader.CreateOutput("result", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(reader.ConnectableAPI(), "result")
    return material


def build_object_layer(obj: ObjectMesh, grasps: Sequence[Grasp], settings: ExportSettings) -> Sdf.Layer:
    """The object as an asset of its own: ``/<name>`` (kind component) with the mesh ``Geom``."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = _new_stage(settings, layer)
    name = object_prim_name(obj)
    root = UsdGeom.Xform.Define(stage, f"/{name}")
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    stage.SetDefaultPrim(root.GetPrim())
    mesh = _define_triangles(stage, f"/{name}/Geom", np.asarray(obj.faces))
    points = settings.positions(obj.vertices)
    mesh.CreatePointsAttr(_vec3f(points))
    mesh.CreateExtentAttr(_extent(points))
    mesh.GetPrim().SetCustomDataByKey("cgen:name", obj.name)
    if obj.source:
        mesh.GetPrim().SetCustomDataByKey("cgen:source", Path(obj.source).name)   # never this machine's path
    contact = object_contact(obj, grasps)
    if contact is None:
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*OBJECT_GREY)]))
    else:
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("contact", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(
            Vt.FloatArray.FromNumpy(contact.astype(np.float32)))
        colors = (1.0 - contact[:, None]) * np.array(OBJECT_GREY) + contact[:, None] * np.array(CONTACT_RED)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f(colors))
    UsdGeom.Scope.Define(stage, f"/{name}/Looks")
    _bind_material(mesh.GetPrim(), _object_material(stage, f"/{name}/Looks/ContactMaterial"))
    return layer


# -- hands --------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandPrims:
    root: UsdSkel.Root
    skeleton: UsdSkel.Skeleton
    animation: UsdSkel.Animation
    mesh: UsdGeom.Mesh


def _skin_material(stage: Usd.Stage) -> UsdShade.Material:
    material, surface = _preview_material(stage, "/Root/Looks/SkinMaterial", roughness=0.55)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*SKIN_TONE))
    return material


def hand_path(side: str) -> str:
    return f"/Root/{SIDE_TITLE[side]}Hand"


def _hand_prims(stage: Usd.Stage, side: str) -> HandPrims:
    """A side's prims, looked up afresh: switching the other hand off in a variant expires
    handles taken before."""
    title, base = SIDE_TITLE[side], hand_path(side)
    return HandPrims(UsdSkel.Root(stage.GetPrimAtPath(base)),
                     UsdSkel.Skeleton(stage.GetPrimAtPath(f"{base}/{title}Skeleton")),
                     UsdSkel.Animation(stage.GetPrimAtPath(f"{base}/{title}Animation")),
                     UsdGeom.Mesh(stage.GetPrimAtPath(f"{base}/{title}HandMesh")))


def _author_hand_constants(stage: Usd.Stage, side: str, hand: HandModel, skin: UsdShade.Material,
                           settings: ExportSettings) -> HandPrims:
    """What every sample of one side shares: joints, topology, UVs, weights, bindings."""
    title, base = SIDE_TITLE[side], hand_path(side)
    root = UsdSkel.Root.Define(stage, base)
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    skeleton = UsdSkel.Skeleton.Define(stage, f"{base}/{title}Skeleton")
    animation = UsdSkel.Animation.Define(stage, f"{base}/{title}Animation")
    names = joint_names(side, settings.naming)
    paths = Vt.TokenArray(joint_paths(names))
    skeleton.CreateJointsAttr(paths)
    skeleton.CreateJointNamesAttr(Vt.TokenArray(names))
    animation.CreateJointsAttr(Vt.TokenArray(list(paths)[:NUM_JOINTS]))   # the tips never move: they keep their rest
    animation.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * NUM_JOINTS))   # never animated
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
    indices, weights = top_influences(np.asarray(asset.weights, np.float64))   # the 16 skinning joints: tips weigh nothing
    binding.CreateJointIndicesPrimvar(False, MAX_INFLUENCES).Set(Vt.IntArray.FromNumpy(indices.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, MAX_INFLUENCES).Set(Vt.FloatArray.FromNumpy(weights.reshape(-1).astype(np.float32)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    _bind_material(mesh.GetPrim(), skin)
    return HandPrims(root, skeleton, animation, mesh)


def _author_rest(prims: HandPrims, hand: HandModel, sample: HandSample, settings: ExportSettings) -> None:
    """What a hand shape decides: the joints at bind and rest, the rest mesh."""
    rig, basis = sample.rig, settings.basis
    frames = basis @ rig.frames
    prims.skeleton.CreateBindTransformsAttr(_matrices4(frames, settings.positions(rig.positions)))
    rest = rig.rest_rotations()
    rest[0] = basis @ rest[0]
    offsets = rig.offsets / settings.meters_per_unit
    offsets[0] = settings.positions(rig.positions[0])
    prims.skeleton.CreateRestTransformsAttr(_matrices4(rest, offsets))

    points = settings.rounded(settings.positions(sample.rest_vertices))
    prims.mesh.CreatePointsAttr(_vec3f(points))
    prims.mesh.CreateExtentAttr(_extent(points))
    normals = settings.directions(vertex_normals(sample.rest_vertices, np.asarray(hand.asset.faces)))
    normals = np.round(normals, NORMAL_DECIMALS)
    prims.mesh.CreateNormalsAttr(_vec3f(normals))
    prims.mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)


def _author_motion(prims: HandPrims, hand: HandModel, sample: HandSample, settings: ExportSettings) -> None:
    """What a sample decides: the keyed joint transforms and the bounds of the moving hand."""
    rotations = sample.rig.local_rotations(sample.rotations)[:, :NUM_JOINTS]
    rotations[:, 0] = settings.basis @ rotations[:, 0]
    translations = np.repeat(sample.rig.offsets[None, :NUM_JOINTS] / settings.meters_per_unit, len(sample.frames), 0)
    translations[:, 0] = settings.positions(sample.roots)
    translations = settings.rounded(translations)
    translations_attr = prims.animation.CreateTranslationsAttr()
    rotations_attr = prims.animation.CreateRotationsAttr()
    for k, frame in enumerate(sample.frames):
        translations_attr.Set(_vec3f(translations[k]), float(frame))
        rotations_attr.Set(_quatf(rotations[k]), float(frame))
    prims.root.CreateExtentAttr(_extent(settings.positions(sample_vertices(sample, hand).reshape(-1, 3))))


def variant_name(index: int) -> str:
    return f"sample_{index:03d}"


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


def provenance_data(settings: ExportSettings, provenance: Mapping[str, Any] | None, samples: int) -> dict[str, Any]:
    """What customLayerData ``cgen`` records: the tool, the caller's provenance (model file and
    hash, seed, generation settings), the export settings and the up axis."""
    from cgen_tool import __version__

    return {"tool": "cgen-tool", "version": __version__, **dict(provenance or {}),
            "samples": samples, "upAxis": settings.up_axis, "objectUpAxis": "+Y",
            "export": {"metersPerUnit": settings.meters_per_unit, "fps": settings.fps,
                       "approachFrames": settings.approach_frames, "liftFrames": settings.lift_frames,
                       "holdFrames": settings.hold_frames, "jointNames": settings.naming}}


def build_stage(obj: ObjectMesh, grasps: Sequence[Grasp], hand_for: HandSource, settings: ExportSettings,
                open_pose: np.ndarray | None = None, object_file: str = "object.usda",
                provenance: Mapping[str, Any] | None = None) -> Sdf.Layer:
    """The stage's root layer, in memory; it references the object's layer at ``./object_file``.
    ``open_pose`` ``[48]``: its finger joints give the approach pose (None: the rest pose,
    fingers open); the wrist rotation always comes from the grasp."""
    lookup = _hand_lookup(hand_for)
    open_values = _check_open_pose(open_pose)
    for index, grasp in enumerate(grasps):
        if grasp.side not in SIDE_TITLE:
            raise CgenError(f"grasp {index}: side must be 'right' or 'left', got {grasp.side!r}")
        lookup(grasp.side).check_fits(grasp, f"grasp {index}")
    sides = [s for s in SIDE_TITLE if any(g.side == s for g in grasps)]
    samples = [hand_sample(g, lookup(g.side), open_values, settings) for g in grasps]

    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = _new_stage(settings, layer)
    _set_timeline(layer, settings)
    stage.GetRootLayer().customLayerData = {"cgen": _layer_value(provenance_data(settings, provenance, len(grasps)))}
    root = UsdGeom.Xform.Define(stage, "/Root")
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.assembly)
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.Scope.Define(stage, "/Root/Looks")
    object_path = f"/Root/{object_prim_name(obj)}"
    holder = UsdGeom.Xform.Define(stage, object_path)
    if settings.lift_frames:
        lift = holder.AddTranslateOp()
        for frame, offset in list(zip(keyed_frames(settings), lift_offsets(settings)))[settings.approach_frames:]:
            lift.Set(Gf.Vec3d(*settings.positions(offset)), float(frame))

    shared = {}
    if sides:
        skin = _skin_material(stage)
        for side in sides:
            hand = lookup(side)
            prims = _author_hand_constants(stage, side, hand, skin, settings)
            own = [s for g, s in zip(grasps, samples) if g.side == side]
            shared[side] = all(np.array_equal(own[0].shape, other.shape) for other in own)
            if shared[side]:
                _author_rest(prims, hand, own[0], settings)
    variants = root.GetPrim().GetVariantSets().AddVariantSet("sample")
    for index, (grasp, sample) in enumerate(zip(grasps, samples)):
        name = variant_name(index)
        variants.AddVariant(name)
        variants.SetVariantSelection(name)
        with variants.GetVariantEditContext():
            hand = lookup(grasp.side)
            prims = _hand_prims(stage, grasp.side)
            if not shared[grasp.side]:
                _author_rest(prims, hand, sample, settings)
            _author_motion(prims, hand, sample, settings)
            for other in sides:
                if other != grasp.side:
                    stage.GetPrimAtPath(hand_path(other)).SetActive(False)
    if grasps:
        variants.SetVariantSelection(variant_name(0))
    del stage   # the object's layer is referenced only now: an open stage would try to compose it unwritten
    layer.GetPrimAtPath(Sdf.Path(object_path)).referenceList.Prepend(Sdf.Reference(f"./{object_file}"))
    return layer


def sample_layer(stage_file: str, index: int, settings: ExportSettings, provenance: Mapping[str, Any]) -> Sdf.Layer:
    """A small stage over the main one (``stage_file``, relative) that selects one sample: what
    a DCC that cannot switch variants (Blender) opens to see that sample."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.subLayerPaths.append(stage_file)
    layer.defaultPrim = "Root"
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, UsdGeom.Tokens.z if settings.up_axis == "Z" else UsdGeom.Tokens.y)
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, settings.meters_per_unit)
    _set_timeline(layer, settings)
    layer.customLayerData = {"cgen": _layer_value({**provenance, "sample": index, "stage": stage_file})}
    over = Sdf.PrimSpec(layer.pseudoRoot, "Root", Sdf.SpecifierOver)
    over.variantSelections["sample"] = variant_name(index)
    return layer


def _layer_bytes(layer: Sdf.Layer, fmt: str) -> bytes:
    """A layer serialised. Crate files can only be written by path with a ``.usdc`` name, so
    those go through a private scratch folder that never sits beside the target."""
    if fmt == "usda":
        return layer.ExportToString().encode("utf-8")
    with tempfile.TemporaryDirectory(prefix="cgen-usd-") as scratch:
        scratch_path = os.path.join(scratch, "layer.usdc")
        if not layer.Export(scratch_path):
            raise CgenError("USD could not serialise the stage as .usdc")
        return Path(scratch_path).read_bytes()


def object_layer_file(stage_path: Path, obj: ObjectMesh) -> str:
    """The object layer's file name beside a stage: the object's name, with the stage's format."""
    name = object_prim_name(obj)
    stem = name if name != stage_path.stem else f"{name}_object"
    return f"{stem}{stage_path.suffix.lower()}"


def export_stage(path: str | os.PathLike, obj: ObjectMesh, grasps: Sequence[Grasp], hand_for: HandSource,
                 preset: str | Mapping[str, Any] = "blender", fps: float | None = None,
                 approach_frames: int | None = None, hold_frames: int | None = None,
                 open_pose: np.ndarray | None = None, *, lift_frames: int | None = None,
                 naming: str | None = None, provenance: Mapping[str, Any] | None = None,
                 sample_stages: bool = False) -> list[Path]:
    """Write the stage for ``obj`` and ``grasps`` to ``path`` (``.usda`` or ``.usdc``), the
    object's layer beside it and, with ``sample_stages``, ``shot.usda`` and one
    ``samples/sample_NNN.usda`` per grasp; returns the files written, the stage first.

    ``hand_for`` maps a side (``"right"``/``"left"``) to its :class:`HandModel`, as a
    callable or a dict. ``preset`` names ``presets/export/<name>.json`` or is a dict with
    the same keys; ``fps``, ``approach_frames``, ``hold_frames``, ``lift_frames`` and
    ``naming`` (``presets/export/naming/<name>.json``) override the preset's values when
    given. ``provenance`` (plain JSON values: model, seed, settings) is recorded in every
    layer's customLayerData. Every input is checked and every layer serialised before
    anything is written; problems raise :class:`CgenError` and leave no file behind.
    """
    path = Path(path)
    fmt = _format_for(path)
    settings = resolve_settings(preset, fps, approach_frames, hold_frames, lift_frames, naming)
    ensure_writable_dir(path.parent)
    object_file = object_layer_file(path, obj)
    stage = build_stage(obj, grasps, hand_for, settings, open_pose, object_file, provenance)
    files = {path: _layer_bytes(stage, fmt),
             path.with_name(object_file): _layer_bytes(build_object_layer(obj, grasps, settings), fmt)}
    if sample_stages:
        record = provenance_data(settings, provenance, len(grasps))
        files[path.with_name(SHOT_FILE)] = _layer_bytes(sample_layer(f"./{path.name}", 0, settings, record), "usda")
        for index in range(len(grasps)):
            layer = sample_layer(f"../{path.name}", index, settings, record)
            files[path.parent / SAMPLES_FOLDER / f"{variant_name(index)}.usda"] = _layer_bytes(layer, "usda")
    if sample_stages:
        ensure_writable_dir(path.parent / SAMPLES_FOLDER)
    for target, data in files.items():
        with atomic_write(target) as handle:
            handle.write(data)
    return list(files)
