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

A two-hand sequence (:mod:`cgen_tool.core.sequence`) becomes a stage of the same hands without
an object or variants, keyed over the sequence's frames (:func:`export_sequence_stage`).

Frames and units. Inside the tool everything is in metres and the scene frame is Y-up
(:mod:`exporters.animation` gives the export target and the animation). A preset's units and
up axis are baked into every authored value by one change of basis, ``p -> s C p`` for
positions and ``R -> C R`` for a joint's frame, with ``s = 1 / metersPerUnit`` and ``C`` the
identity for Y-up presets or +90 degrees about X (+Y becomes +Z) for Z-up ones. The rig's
joint-local rotations do not depend on ``C`` (``B_p^T R_j B_j`` is the same in any axes), only
the root's does. No transform sits above the geometry, so every value reads in the stage's
own units. Left hands come from the mirrored hand model, whose joint frames are proper
rotations: no reflection is ever written as a joint transform (Blender drops such
animations). Only keyed frames get a time sample; lengths are stored to 0.01 mm.

Samples. ``/Root`` has one variant set ``sample`` with one variant per sample in input order
(``sample_003`` is the fourth grasp, whichever its side, the numbering of ``hand_003.obj``
and grasps.json; a two-hand pair, :func:`~cgen_tool.core.types.sample_groups`, is one sample
with both hands). A variant holds what its sample decides: its hands' animation and extent,
a hand it has not switched off, and, only when samples of a side differ in hand shape,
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
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.hand_layout import NUM_JOINTS
from cgen_tool.core.sequence import TwoHandSequence
from cgen_tool.core.types import Grasp, ObjectMesh, sample_groups
from exporters.animation import (START_FRAME, ExportSettings, HandSample, check_open_pose, hand_sample, keyed_frames,
                                 lift_offsets, quaternions, resolve_settings, sample_vertices, track_sample)
from exporters.looks import OBJECT_GREY, SKIN_TONE, object_colors, object_contact, skin_colors
from exporters.rig import MAX_INFLUENCES, joint_names, joint_paths, top_influences

if TYPE_CHECKING:   # exporters take hand models from their caller and never import the hand layer
    from cgen_tool.hand.model import HandModel

SUFFIXES = (".usda", ".usdc")
SIDE_TITLE = {"right": "Right", "left": "Left"}
ROTATION_DECIMALS = 6           # quaternion components: about a micro-radian
NORMAL_DECIMALS = 4
SAMPLES_FOLDER = "samples"
SHOT_FILE = "shot.usda"
_RESERVED_PRIMS = {"Looks", "RightHand", "LeftHand"}

HandSource = Callable[[str], "HandModel"] | Mapping[str, "HandModel"]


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


def _quatf(quats: np.ndarray) -> Vt.QuatfArray:
    """Unit quaternions ``[N, 4]`` (w, x, y, z) as what SkelAnimation holds."""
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
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f(object_colors(obj, grasps)))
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
    """A constant skin tone: Blender's importer maps a constant diffuseColor (one read from a
    primvar arrives as its default grey); the vertex colours travel as displayColor."""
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
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f(np.round(skin_colors(hand), 3)))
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
    quats = np.round(quaternions(rotations), ROTATION_DECIMALS)   # every frame at once; to a micro-radian
    translations_attr = prims.animation.CreateTranslationsAttr()
    rotations_attr = prims.animation.CreateRotationsAttr()
    for k, frame in enumerate(sample.frames):
        translations_attr.Set(_vec3f(translations[k]), float(frame))
        rotations_attr.Set(_quatf(quats[k]), float(frame))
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


def _format_for(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise CgenError(f"{path}: unsupported USD format {path.suffix or '(no suffix)'!r}; use .usda or .usdc")
    return suffix[1:]


# -- the stage ----------------------------------------------------------------------------


def provenance_data(settings: ExportSettings, provenance: Mapping[str, Any] | None, samples: int,
                    object_up: str = "y") -> dict[str, Any]:
    """What customLayerData ``cgen`` records: the tool, the caller's provenance (model file and
    hash, seed, generation settings), the export settings, the stage's up axis and the
    object file's (``objectUpAxis``: which of its axes was stood up as the scene's +Y)."""
    from cgen_tool import __version__

    return {"tool": "cgen-tool", "version": __version__, **dict(provenance or {}),
            "samples": samples, "upAxis": settings.up_axis, "objectUpAxis": object_up,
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
    open_values = check_open_pose(open_pose)
    for index, grasp in enumerate(grasps):
        if grasp.side not in SIDE_TITLE:
            raise CgenError(f"grasp {index}: side must be 'right' or 'left', got {grasp.side!r}")
        lookup(grasp.side).check_fits(grasp, f"grasp {index}")
    sides = [s for s in SIDE_TITLE if any(g.side == s for g in grasps)]
    samples = [hand_sample(g, lookup(g.side), open_values, settings) for g in grasps]

    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = _new_stage(settings, layer)
    _set_timeline(layer, settings)
    stage.GetRootLayer().customLayerData = {"cgen": _layer_value(provenance_data(settings, provenance,
                                                                                 len(sample_groups(grasps)), obj.up_axis))}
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
    for index, group in enumerate(sample_groups(grasps)):
        name = variant_name(index)
        variants.AddVariant(name)
        variants.SetVariantSelection(name)
        with variants.GetVariantEditContext():
            for k in group:        # one hand, or the two hands of a pair
                grasp, sample = grasps[k], samples[k]
                hand = lookup(grasp.side)
                prims = _hand_prims(stage, grasp.side)
                if not shared[grasp.side]:
                    _author_rest(prims, hand, sample, settings)
                _author_motion(prims, hand, sample, settings)
            own = {grasps[k].side for k in group}
            for other in sides:
                if other not in own:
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
        record = provenance_data(settings, provenance, len(sample_groups(grasps)), obj.up_axis)
        files[path.with_name(SHOT_FILE)] = _layer_bytes(sample_layer(f"./{path.name}", 0, settings, record), "usda")
        for index in range(len(sample_groups(grasps))):
            layer = sample_layer(f"../{path.name}", index, settings, record)
            files[path.parent / SAMPLES_FOLDER / f"{variant_name(index)}.usda"] = _layer_bytes(layer, "usda")
    if sample_stages:
        ensure_writable_dir(path.parent / SAMPLES_FOLDER)
    for target, data in files.items():
        with atomic_write(target) as handle:
            handle.write(data)
    return list(files)


# -- two-hand sequences -------------------------------------------------------------------


def build_sequence_stage(sequence: TwoHandSequence, hand_for: HandSource, settings: ExportSettings,
                         provenance: Mapping[str, Any] | None = None,
                         contacts: Mapping[str, np.ndarray] | None = None) -> Sdf.Layer:
    """A two-hand sequence's stage: ``/Root`` with a SkelRoot per hand (the rig, skin and
    materials of an object stage), keyed at every frame its hand is present and invisible
    where it is absent; frame ``k`` is time code ``1 + k`` at the sequence's frame rate.
    ``contacts`` (``{side: [F, V]}`` in 0..1) become each hand mesh's time-sampled ``contact``
    primvar: where it touches the other hand."""
    lookup = _hand_lookup(hand_for)
    for side, track in sequence.tracks.items():
        first = int(np.flatnonzero(track.present)[0])
        lookup(side).check_fits(Grasp(side, track.pose[first], track.shape[first], track.trans[first], hand=track.hand),
                                f"{side} hand, frame {first}")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = _new_stage(settings, layer)
    layer.startTimeCode, layer.endTimeCode = START_FRAME, START_FRAME + sequence.frames - 1
    layer.timeCodesPerSecond = layer.framesPerSecond = sequence.fps
    record = {**provenance_data(settings, provenance, 0), "frames": sequence.frames, "fps": sequence.fps,
              "source": sequence.source}
    record.pop("samples")
    layer.customLayerData = {"cgen": _layer_value(record)}
    root = UsdGeom.Xform.Define(stage, "/Root")
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.assembly)
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.Scope.Define(stage, "/Root/Looks")
    skin = _skin_material(stage)
    for side in (s for s in SIDE_TITLE if s in sequence.tracks):
        hand, track = lookup(side), sequence.tracks[side]
        prims = _author_hand_constants(stage, side, hand, skin, settings)
        sample = track_sample(track, hand)
        _author_rest(prims, hand, sample, settings)
        _author_motion(prims, hand, sample, settings)
        if contacts is not None and side in contacts:
            _author_contact(prims.mesh, np.asarray(contacts[side], np.float32))
        if not track.present.all():
            visibility = prims.root.CreateVisibilityAttr()
            for k in range(sequence.frames):
                if k == 0 or track.present[k] != track.present[k - 1]:
                    shown = UsdGeom.Tokens.inherited if track.present[k] else UsdGeom.Tokens.invisible
                    visibility.Set(shown, float(START_FRAME + k))
    del stage
    return layer


def _author_contact(mesh: UsdGeom.Mesh, contact: np.ndarray) -> None:
    """``contact [F, V]`` as a vertex primvar sampled at the frames where it changes: a frame
    is skipped where it and both its neighbours touch nothing (the zeros around it hold)."""
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("contact", Sdf.ValueTypeNames.FloatArray,
                                                      UsdGeom.Tokens.vertex)
    touching = (contact > 0).any(1)
    near = touching | np.r_[touching[1:], False] | np.r_[False, touching[:-1]]
    for k in range(len(contact)):
        if near[k] or k in (0, len(contact) - 1):
            primvar.Set(Vt.FloatArray.FromNumpy(np.round(contact[k], 3)), float(START_FRAME + k))


def export_sequence_stage(path: str | os.PathLike, sequence: TwoHandSequence, hand_for: HandSource,
                          preset: str | Mapping[str, Any] = "blender", *, naming: str | None = None,
                          provenance: Mapping[str, Any] | None = None,
                          contacts: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write :func:`build_sequence_stage`'s stage to ``path`` (``.usda`` or ``.usdc``) with the
    export preset's units, up axis and joint names (its timeline is the sequence's)."""
    path = Path(path)
    fmt = _format_for(path)
    settings = resolve_settings(preset, naming=naming)
    ensure_writable_dir(path.parent)
    data = _layer_bytes(build_sequence_stage(sequence, hand_for, settings, provenance, contacts), fmt)
    with atomic_write(path) as handle:
        handle.write(data)
    return path
