"""USD stages: every registered validator passes, and UsdSkel's own skinning, read back
from the written file, reproduces the tool's posed hands for every sample and preset."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdValidation

from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.core.rotations import axis_angle_to_matrix
from exporters.usd import APPROACH_DISTANCE, export_stage, palm_normal, top_influences

PRESETS = {"blender": ("Z", 1.0), "maya": ("Y", 0.01), "houdini": ("Y", 1.0), "omniverse": ("Z", 0.01)}
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
SIDES = {"right": "/Root/RightHand", "left": "/Root/LeftHand"}
START, END = 1, 1 + 24 + 12
MM = 1e-3


@pytest.fixture(scope="module")
def hands() -> dict[str, HandModel]:
    return {side: HandModel.builtin(side) for side in SIDES}


def _random_grasps(hand: HandModel, n: int, generator: torch.Generator) -> list[Grasp]:
    """Random in-limit finger poses with a random wrist rotation, placed beside the object."""
    raw = torch.randn(n, 48, generator=generator) * 0.4
    raw[:, :3] = torch.randn(n, 3, generator=generator)
    pose = hand.project_to_limits(raw).detach().double().numpy()
    trans = np.array([0.09, 0.0, 0.0]) + torch.randn(n, 3, generator=generator).double().numpy() * 0.02
    return [Grasp(hand.side, pose[i], hand.asset.shape_space.default.copy(), trans[i]) for i in range(n)]


@pytest.fixture(scope="module")
def scene(hands) -> tuple[ObjectMesh, list[Grasp]]:
    """A 4 cm sphere with a contact map, two right grasps and one left, interleaved."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    points, faces = trimesh.sample.sample_surface(sphere, 512, seed=1)
    contact = np.exp(-np.linalg.norm(points - [0.04, 0.0, 0.0], axis=1) / 0.02)
    maps = ContactMaps(points, sphere.face_normals[faces], contact, np.zeros(512, int), np.tile([1.0, 0, 0], (512, 1)))
    generator = torch.Generator().manual_seed(0)
    right = _random_grasps(hands["right"], 2, generator)
    left = _random_grasps(hands["left"], 1, generator)
    right[0].maps = maps
    obj = ObjectMesh("sphere", np.asarray(sphere.vertices), np.asarray(sphere.faces))
    return obj, [right[0], left[0], right[1]]


@pytest.fixture(scope="module")
def stages(tmp_path_factory, scene, hands) -> dict[tuple[str, str], str]:
    """Each preset written once as .usda; blender and omniverse also as .usdc."""
    folder = tmp_path_factory.mktemp("stages")
    obj, grasps = scene
    written = {}
    for preset, suffix in [(p, ".usda") for p in PRESETS] + [("blender", ".usdc"), ("omniverse", ".usdc")]:
        path = folder / f"{preset}{suffix}"
        export_stage(path, obj, grasps, hands, preset)
        written[preset, suffix] = str(path)
    return written


def to_internal(points: np.ndarray, preset: str) -> np.ndarray:
    """Undo a preset's units and up axis: stage values -> metres in the Y-up scene frame."""
    up, meters_per_unit = PRESETS[preset]
    points = np.asarray(points, np.float64) * meters_per_unit
    return points @ Y_TO_Z if up == "Z" else points


def by_side(grasps: list[Grasp], side: str) -> list[Grasp]:
    return [g for g in grasps if g.side == side]


def posed_vertices(hand: HandModel, pose: np.ndarray, shape: np.ndarray, trans: np.ndarray) -> np.ndarray:
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype)[None]  # noqa: E731
    return hand.skin(t(pose), t(shape), t(trans)).vertices[0].double().numpy()


def open_vertices(hand: HandModel, grasp: Grasp) -> np.ndarray:
    """The approach pose as the export defines it: fingers at rest, the wrist as in the
    grasp, backed off APPROACH_DISTANCE against the palm normal."""
    rotation = axis_angle_to_matrix(torch.as_tensor(grasp.pose[:3])).numpy()
    world_normal = rotation @ palm_normal(hand)
    pose = np.concatenate([grasp.pose[:3], np.zeros(45)])
    return posed_vertices(hand, pose, grasp.shape, grasp.trans - APPROACH_DISTANCE * world_normal)


def skinned_points(stage: Usd.Stage, side: str, time: float) -> np.ndarray:
    """UsdSkel's own linear blend skinning of the side's mesh at ``time``, stage units."""
    root = UsdSkel.Root(stage.GetPrimAtPath(SIDES[side]))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    xforms = cache.GetSkelQuery(binding.GetSkeleton()).ComputeSkinningTransforms(time)
    (target,) = binding.GetSkinningTargets()
    points = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(time)
    assert target.ComputeSkinnedPoints(xforms, points, time)
    return np.array(points, np.float64)


def select_sample(stage: Usd.Stage, side: str, index: int) -> None:
    stage.GetPrimAtPath(SIDES[side]).GetVariantSet("sample").SetVariantSelection(f"sample_{index:03d}")


def validation_errors(stage: Usd.Stage) -> list[str]:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    results = UsdValidation.ValidationContext(validators).Validate(stage)
    return [f"{r.GetValidator().GetMetadata().name}: {r.GetMessage()}" for r in results
            if r.GetType() == UsdValidation.ValidationErrorType.Error]


# -- validation -----------------------------------------------------------------------------


def test_all_registered_validators_are_loaded_and_can_fail():
    """The registry holds the UsdGeom, UsdShade, UsdSkel, UsdUtils and core validators, and
    they report errors on a stage that breaks the rules (so a clean run means something)."""
    names = {v.GetMetadata().name for v in UsdValidation.ValidationRegistry().GetOrLoadAllValidators()}
    for family in ("usdValidation:", "usdGeomValidators:", "usdShadeValidators:", "usdSkelValidators:", "usdUtilsValidators:"):
        assert any(n.startswith(family) for n in names), family
    broken = Usd.Stage.CreateInMemory()
    mesh = UsdGeom.Mesh.Define(broken, "/Mesh")
    mesh.GetPrim().CreateRelationship("skel:skeleton")          # skel binding without BindingAPI
    errors = validation_errors(broken)
    assert any("StageMetadataChecker" in e for e in errors)
    assert any("SkelBindingApiAppliedValidator" in e for e in errors)


@pytest.mark.parametrize("key", [("blender", ".usda"), ("blender", ".usdc"), ("maya", ".usda"),
                                 ("houdini", ".usda"), ("omniverse", ".usda"), ("omniverse", ".usdc")],
                         ids=lambda k: "".join(k))
def test_every_validator_reports_no_errors(stages, key):
    stage = Usd.Stage.Open(stages[key])
    assert validation_errors(stage) == []
    for side in SIDES:                                          # and in every sample, not just the selected one
        for index, _ in enumerate(stage.GetPrimAtPath(SIDES[side]).GetVariantSet("sample").GetVariantNames()):
            select_sample(stage, side, index)
            assert validation_errors(stage) == []


# -- stage layout ---------------------------------------------------------------------------


@pytest.mark.parametrize("preset", PRESETS)
def test_stage_metadata_follows_the_preset(stages, preset):
    stage = Usd.Stage.Open(stages[preset, ".usda"])
    up, meters_per_unit = PRESETS[preset]
    assert UsdGeom.GetStageUpAxis(stage) == up
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(meters_per_unit)
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Root")
    assert stage.GetDefaultPrim().IsA(UsdGeom.Xform)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (START, END)
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 24


def test_usdc_is_a_crate_file_with_the_same_content(stages):
    with open(stages["blender", ".usdc"], "rb") as handle:
        assert handle.read(8) == b"PXR-USDC"
    text, crate = (Usd.Stage.Open(stages["blender", s]) for s in (".usda", ".usdc"))
    for stage in (text, crate):
        select_sample(stage, "right", 1)
    assert np.allclose(skinned_points(text, "right", END), skinned_points(crate, "right", END), atol=1e-6)


def test_skeletons_have_16_uniquely_named_joints_and_proper_bind_transforms(stages):
    stage = Usd.Stage.Open(stages["maya", ".usda"])
    leaves = []
    for side, path in SIDES.items():
        skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(f"{path}/{side.capitalize()}Skeleton"))
        joints = list(skeleton.GetJointsAttr().Get())
        assert len(joints) == 16
        leaves += [Sdf.Path(j).name for j in joints]
        binds = skeleton.GetBindTransformsAttr().Get()
        rests = skeleton.GetRestTransformsAttr().Get()
        topology = UsdSkel.Topology(joints)
        assert topology.Validate()[0]
        for j, bind in enumerate(binds):
            assert bind.ExtractRotationMatrix().GetDeterminant() == pytest.approx(1.0)
            assert np.allclose(np.array(bind.ExtractRotationMatrix()), np.eye(3))   # world-aligned rest frames
            parent = topology.GetParent(j)
            composed = rests[j] * binds[parent] if parent >= 0 else rests[j]
            assert np.allclose(np.array(composed), np.array(bind), atol=1e-4)       # rest = offset to parent
    assert len(set(leaves)) == 32 and "R_wrist" in leaves and "L_index1" in leaves


def test_hand_mesh_is_skinned_with_four_normalised_influences_uvs_and_normals(stages, hands):
    stage = Usd.Stage.Open(stages["blender", ".usda"])
    asset = hands["right"].asset
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/RightHand/RightHandMesh"))
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    assert mesh.GetPrim().HasAPI(UsdSkel.BindingAPI)
    indices, weights = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    assert indices.GetElementSize() == weights.GetElementSize() == 4
    w = np.array(weights.Get()).reshape(-1, 4)
    assert w.shape[0] == asset.vertices.shape[0] and np.allclose(w.sum(1), 1.0, atol=1e-6)
    assert np.array(indices.Get()).max() <= 15
    assert binding.GetGeomBindTransformAttr().Get() == Gf.Matrix4d(1.0)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert np.array_equal(np.array(st.GetIndices()), asset.face_uv.reshape(-1))
    assert np.allclose(np.array(st.Get()), asset.uv, atol=1e-6)
    normals = np.array(mesh.GetNormalsAttr().Get())
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    assert normals.shape == asset.vertices.shape and np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_top_influences_keep_the_four_largest_and_renormalise():
    """MANO spreads weight over up to 16 joints; DCCs take four per vertex."""
    rng = np.random.default_rng(0)
    dense = rng.dirichlet(np.ones(16), size=50)
    indices, weights = top_influences(dense)
    assert indices.shape == weights.shape == (50, 4)
    assert np.allclose(weights.sum(1), 1.0)
    kept = np.take_along_axis(dense, indices, 1)
    assert np.allclose(weights, kept / kept.sum(1, keepdims=True))
    assert (kept.min(1) >= np.sort(dense, 1)[:, -4]).all()


def test_object_carries_the_contact_map_and_materials(stages, scene):
    obj, grasps = scene
    stage = Usd.Stage.Open(stages["maya", ".usda"])
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Object"))
    assert np.allclose(to_internal(mesh.GetPointsAttr().Get(), "maya"), obj.vertices, atol=1e-6)
    contact = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("contact")
    assert contact.GetInterpolation() == UsdGeom.Tokens.vertex
    maps = grasps[0].maps
    nearest = np.argmin(np.linalg.norm(obj.vertices[:, None] - maps.points[None], axis=2), axis=1)
    assert np.allclose(np.array(contact.Get()), maps.contact[nearest], atol=1e-6)
    colors = mesh.GetDisplayColorPrimvar()
    assert colors.GetInterpolation() == UsdGeom.Tokens.vertex and len(colors.Get()) == len(obj.vertices)
    for path in ("/Root/Object", "/Root/RightHand/RightHandMesh", "/Root/LeftHand/LeftHandMesh"):
        material, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(path)).ComputeBoundMaterial()
        shader = material.ComputeSurfaceSource()[0]
        assert shader.GetIdAttr().Get() == "UsdPreviewSurface", path


def test_sample_properties_have_no_opinion_outside_the_variants(stages):
    """A direct opinion would win over every variant and freeze the stage on one sample."""
    layer = Sdf.Layer.FindOrOpen(stages["blender", ".usda"])
    switched = {"Animation": ("translations", "rotations", "scales"),
                "Skeleton": ("bindTransforms", "restTransforms"),
                "HandMesh": ("points", "normals", "extent")}
    for side, path in SIDES.items():
        title = side.capitalize()
        for prim, properties in switched.items():
            spec = layer.GetPrimAtPath(f"{path}/{title}{prim}")
            assert not set(properties) & set(spec.properties.keys()), (path, prim)
            variant = layer.GetPrimAtPath(f"{path}{{sample=sample_000}}{title}{prim}")
            assert set(properties) <= set(variant.properties.keys()), (path, prim)


# -- skinning read-back -----------------------------------------------------------------------


@pytest.mark.parametrize("preset", PRESETS)
def test_usdskel_skinning_reproduces_every_sample(stages, scene, hands, preset):
    """Last frame: the grasp; first frame: the open approach pose; for each variant and side."""
    _, grasps = scene
    stage = Usd.Stage.Open(stages[preset, ".usda"])
    for side, hand in hands.items():
        for index, grasp in enumerate(by_side(grasps, side)):
            select_sample(stage, side, index)
            last = to_internal(skinned_points(stage, side, END), preset)
            expected = posed_vertices(hand, grasp.pose, grasp.shape, grasp.trans)
            assert np.abs(last - expected).max() < MM, (side, index, "grasp")
            arrival = to_internal(skinned_points(stage, side, START + 24), preset)   # reached, then held
            assert np.abs(arrival - expected).max() < MM, (side, index, "arrival")
            first = to_internal(skinned_points(stage, side, START), preset)
            assert np.abs(first - open_vertices(hand, grasp)).max() < MM, (side, index, "approach")


def test_samples_differ_and_the_approach_backs_away(stages, scene, hands):
    """Guards the read-back test against a stage that shows one pose for every variant."""
    _, grasps = scene
    stage = Usd.Stage.Open(stages["blender", ".usda"])
    finals = []
    for index in range(2):
        select_sample(stage, "right", index)
        finals.append(skinned_points(stage, "right", END))
    assert np.abs(finals[0] - finals[1]).max() > 0.01
    palm = palm_normal(hands["right"])
    assert np.linalg.norm(palm) == pytest.approx(1.0) and palm[1] < -0.8    # the palm faces -y at rest
    start, end = (skinned_points(stage, "right", t).mean(0) for t in (START, END))
    assert np.linalg.norm(start - end) == pytest.approx(APPROACH_DISTANCE, abs=0.01)


def test_left_hand_is_the_mirrored_right_with_proper_rotations(stages, hands):
    stage = Usd.Stage.Open(stages["houdini", ".usda"])
    right = np.array(stage.GetPrimAtPath("/Root/RightHand/RightHandMesh").GetAttribute("points").Get())
    left = np.array(stage.GetPrimAtPath("/Root/LeftHand/LeftHandMesh").GetAttribute("points").Get())
    assert np.allclose(left, right * [1.0, 1.0, -1.0], atol=1e-6)
    animation = UsdSkel.Animation(stage.GetPrimAtPath("/Root/LeftHand/LeftAnimation"))
    for time in animation.GetRotationsAttr().GetTimeSamples():
        quats = animation.GetRotationsAttr().Get(time)
        assert all(abs(q.GetLength() - 1.0) < 1e-5 for q in quats)
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Root/LeftHand/LeftSkeleton"))
    assert all(m.ExtractRotationMatrix().GetDeterminant() == pytest.approx(1.0)
               for m in skeleton.GetBindTransformsAttr().Get())


# -- bad input --------------------------------------------------------------------------------


def _export_fails(path, scene, hands, message, **kwargs) -> None:
    obj, grasps = scene
    with pytest.raises(CgenError, match=message) as info:
        export_stage(path, obj, kwargs.pop("grasps", grasps), hands, **kwargs)
    assert "\n" not in str(info.value)


def test_unknown_preset(tmp_path, scene, hands):
    _export_fails(tmp_path / "scene.usda", scene, hands, "unknown export preset 'nope'", preset="nope")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["scene.usdz", "scene.obj", "scene"])
def test_unknown_extension(tmp_path, scene, hands, name):
    _export_fails(tmp_path / name, scene, hands, "unsupported USD format")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_unwritable_folder(tmp_path, scene, hands, suffix):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    _export_fails(blocker / "out" / f"scene{suffix}", scene, hands, "not writable")
    assert [p.name for p in tmp_path.iterdir()] == ["a-file"]


def test_bad_grasp_or_preset_values_leave_no_file(tmp_path, scene, hands):
    _, grasps = scene
    broken = Grasp("right", np.full(48, np.nan), grasps[0].shape, grasps[0].trans)
    _export_fails(tmp_path / "scene.usdc", scene, hands, "grasp 0: pose contains NaN", grasps=[broken])
    _export_fails(tmp_path / "scene.usda", scene, hands, "upAxis must be 'Y' or 'Z'",
                  preset={"upAxis": "X", "metersPerUnit": 1.0})
    assert list(tmp_path.iterdir()) == []


def test_missing_hand_model(tmp_path, scene, hands):
    obj, grasps = scene
    with pytest.raises(CgenError, match="no hand model given for the left hand"):
        export_stage(tmp_path / "scene.usda", obj, grasps, {"right": hands["right"]})
    assert list(tmp_path.iterdir()) == []
