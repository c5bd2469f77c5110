"""USD stages: every registered validator passes, UsdSkel's own skinning, read back from the
written file, reproduces the tool's posed hands for every sample, preset and naming, the rig
follows the fingers, and the layout is what a pipeline expects (kinds, extents, the object's
own layer, relative paths, provenance, per-sample stages)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdValidation

import cgen_tool
import usd_read

from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.core.rotations import axis_angle_to_matrix
from exporters.animation import APPROACH_DISTANCE, LIFT_DISTANCE, palm_normal
from exporters.rig import BONE_CHILD, JOINT_KEYS, NUM_RIG_JOINTS, RIG_PARENTS, joint_names, naming_names, top_influences
from exporters.usd import export_stage

PRESETS = {"blender": ("Z", 1.0), "maya": ("Y", 0.01), "houdini": ("Y", 1.0), "omniverse": ("Z", 0.01)}
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
SIDES = {"right": "/Root/RightHand", "left": "/Root/LeftHand"}
START, END = 1, 1 + 24 + 12
MM = 1e-3
OBJECT = "/Root/sphere"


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
    """Each preset written once as .usda (each in its own folder, with the object's layer);
    blender and omniverse also as .usdc; maya with the unreal names, houdini with mixamo's."""
    obj, grasps = scene
    naming = {"maya": "unreal", "houdini": "mixamo"}
    written = {}
    for preset, suffix in [(p, ".usda") for p in PRESETS] + [("blender", ".usdc"), ("omniverse", ".usdc")]:
        path = tmp_path_factory.mktemp(f"{preset}{suffix[1:]}") / f"stage{suffix}"
        export_stage(path, obj, grasps, hands, preset, naming=naming.get(preset), sample_stages=True,
                     provenance={"model": {"file": "contactgen_cpu.pt", "sha256": "ab12"}, "seed": 7})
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
    return usd_read.skinned_points(stage, SIDES[side], time)


def select_sample(stage: Usd.Stage, index: int) -> None:
    """Samples are numbered over both sides, in the order they were given."""
    stage.GetPrimAtPath("/Root").GetVariantSet("sample").SetVariantSelection(f"sample_{index:03d}")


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
    assert stage.GetCompositionErrors() == []                    # the object's layer resolved
    for index, _ in enumerate(stage.GetPrimAtPath("/Root").GetVariantSet("sample").GetVariantNames()):
        select_sample(stage, index)                              # every sample, not just the selected one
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
        select_sample(stage, 2)
    assert np.allclose(skinned_points(text, "right", END), skinned_points(crate, "right", END), atol=1e-6)


def test_kinds_extents_and_the_object_in_its_own_layer(stages, scene, hands):
    """The model hierarchy a pipeline walks; the object referenced from its own file by a
    relative path, named after the object; each SkelRoot bounds its moving hand."""
    obj, grasps = scene
    path = Path(stages["maya", ".usda"])
    stage = Usd.Stage.Open(str(path))
    assert Usd.ModelAPI(stage.GetPrimAtPath("/Root")).GetKind() == Kind.Tokens.assembly
    for prim in (OBJECT, SIDES["right"], SIDES["left"]):
        assert Usd.ModelAPI(stage.GetPrimAtPath(prim)).GetKind() == Kind.Tokens.component, prim
    references = Sdf.Layer.FindOrOpen(str(path)).GetPrimAtPath(OBJECT).referenceList.prependedItems
    assert [r.assetPath for r in references] == ["./sphere.usda"]
    assert (path.parent / "sphere.usda").is_file()
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"{OBJECT}/Geom"))
    assert np.allclose(to_internal(mesh.GetPointsAttr().Get(), "maya"), obj.vertices, atol=1e-6)
    for index, grasp in enumerate(grasps):
        select_sample(stage, index)
        extent = np.array(UsdGeom.Boundable(stage.GetPrimAtPath(SIDES[grasp.side])).GetExtentAttr().Get())
        swept = np.concatenate([skinned_points(stage, grasp.side, t) for t in range(START, END + 1)])
        tolerance = 1e-4 / 0.01                                        # 0.1 mm, in centimetres
        assert np.allclose(extent, [swept.min(0), swept.max(0)], atol=tolerance), index   # bounds, and tightly


def test_one_variant_set_shows_only_its_samples_hand(stages, scene):
    """Samples are numbered over both sides; each shows its own hand and switches the other off."""
    _, grasps = scene
    stage = Usd.Stage.Open(stages["blender", ".usda"])
    assert stage.GetPrimAtPath(SIDES["right"]).GetVariantSets().GetNames() == []
    names = stage.GetPrimAtPath("/Root").GetVariantSet("sample").GetVariantNames()
    assert names == ["sample_000", "sample_001", "sample_002"]
    for index, grasp in enumerate(grasps):
        select_sample(stage, index)
        other = "left" if grasp.side == "right" else "right"
        assert stage.GetPrimAtPath(SIDES[grasp.side]).IsActive()
        assert not stage.GetPrimAtPath(SIDES[other]).IsActive()


def test_layer_data_records_the_provenance_and_no_path_of_this_machine(stages, tmp_path_factory):
    path = Path(stages["omniverse", ".usda"])
    stage = Usd.Stage.Open(str(path))
    data = stage.GetRootLayer().customLayerData["cgen"]
    assert data["tool"] == "cgen-tool" and data["version"] == cgen_tool.__version__
    assert data["model"] == {"file": "contactgen_cpu.pt", "sha256": "ab12"} and data["seed"] == 7
    assert data["upAxis"] == "Z" and data["samples"] == 3
    assert data["export"]["metersPerUnit"] == pytest.approx(0.01) and data["export"]["jointNames"] == "cgen"
    for written in path.parent.rglob("*.usda"):
        text = written.read_text()
        assert str(path.parent) not in text and str(Path.home()) + "/" not in text, written


def test_static_data_is_authored_once_and_only_motion_in_the_variants(stages):
    """All samples share the hand shape here: its rest data sits outside the variants, and a
    property lives in exactly one of the two places (an opinion outside would win)."""
    layer = Sdf.Layer.FindOrOpen(stages["blender", ".usda"])
    for side, path in SIDES.items():
        title = side.capitalize()
        animation = layer.GetPrimAtPath(f"{path}/{title}Animation")
        assert {"scales", "joints"} <= set(animation.properties.keys())
        assert not {"translations", "rotations"} & set(animation.properties.keys())
        assert animation.properties["scales"].GetInfo("timeSamples") == {}      # scales are never keyed
        assert {"bindTransforms", "restTransforms"} <= set(layer.GetPrimAtPath(f"{path}/{title}Skeleton").properties.keys())
        assert {"points", "normals"} <= set(layer.GetPrimAtPath(f"{path}/{title}HandMesh").properties.keys())
    variant = layer.GetPrimAtPath("/Root{sample=sample_001}LeftHand")
    assert "extent" in variant.properties.keys()
    motion = variant.nameChildren["LeftAnimation"].properties
    assert set(motion.keys()) == {"translations", "rotations"}
    keyed = motion["rotations"].GetInfo("timeSamples")
    assert sorted(keyed) == list(range(START, START + 25))                    # the hold repeats the arrival
    assert layer.GetPrimAtPath("/Root{sample=sample_001}RightHand").GetInfo("active") is False


def test_different_hand_shapes_put_the_rest_data_in_the_variants(tmp_path, scene, hands):
    obj, grasps = scene
    wide = Grasp("right", grasps[2].pose, grasps[2].shape + 0.5, grasps[2].trans)
    path = tmp_path / "stage.usda"
    export_stage(path, obj, [grasps[0], wide], hands, "houdini")
    layer = Sdf.Layer.FindOrOpen(str(path))
    assert "points" not in layer.GetPrimAtPath("/Root/RightHand/RightHandMesh").properties.keys()
    stage = Usd.Stage.Open(str(path))
    for index, grasp in enumerate([grasps[0], wide]):
        assert "points" in layer.GetPrimAtPath(f"/Root{{sample=sample_{index:03d}}}RightHand").nameChildren[
            "RightHandMesh"].properties.keys()
        select_sample(stage, index)
        expected = posed_vertices(hands["right"], grasp.pose, grasp.shape, grasp.trans)
        assert np.abs(skinned_points(stage, "right", END) - expected).max() < MM


def test_twenty_grasps_take_a_third_of_the_earlier_size(tmp_path, scene, hands):
    """The earlier layout wrote every sample's mesh, bind data and scales inside its variant and
    keyed all 37 frames at full float precision: 4,441,481 bytes for this content (20 grasps,
    both hands, an icosphere of 642 vertices; measured with that exporter)."""
    generator = torch.Generator().manual_seed(0)
    grasps = []
    for k in range(20):
        hand = hands["right" if k % 2 == 0 else "left"]
        grasps += _random_grasps(hand, 1, generator)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    files = export_stage(tmp_path / "stage.usda", ObjectMesh("ball", sphere.vertices, sphere.faces), grasps, hands)
    total = sum(f.stat().st_size for f in files)
    assert total <= 4_441_481 / 3, total


def test_skeletons_have_21_joints_with_tips_and_frames_along_the_bones(stages, hands):
    stage = Usd.Stage.Open(stages["maya", ".usda"])
    leaves = []
    for side, path in SIDES.items():
        select_sample(stage, 0 if side == "right" else 1)              # the other hand is switched off
        skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(f"{path}/{side.capitalize()}Skeleton"))
        joints = list(skeleton.GetJointsAttr().Get())
        assert len(joints) == NUM_RIG_JOINTS == 21
        leaves += [Sdf.Path(j).name for j in joints]
        assert [Sdf.Path(j).name for j in joints] == joint_names(side, "unreal")
        binds = np.array(skeleton.GetBindTransformsAttr().Get())          # row-vector matrices, centimetres
        rests = skeleton.GetRestTransformsAttr().Get()
        topology = UsdSkel.Topology(joints)
        assert topology.Validate()[0]
        assert [topology.GetParent(j) for j in range(21)] == list(RIG_PARENTS)
        for j in range(21):
            rotation = binds[j, :3, :3].T                               # column-vector axes in stage space
            assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-5)
            parent = topology.GetParent(j)
            composed = rests[j] * Gf.Matrix4d(binds[parent].tolist()) if parent >= 0 else rests[j]
            assert np.allclose(np.array(composed), binds[j], atol=1e-3)   # rest = local to the parent
            if j < 16:                                                  # +Y points at the child
                bone = binds[BONE_CHILD[j], 3, :3] - binds[j, 3, :3]
                assert rotation[:, 1] @ bone / np.linalg.norm(bone) > np.cos(np.radians(0.1)), (side, j)
        # one curl axis per finger: the three joints' X axes agree within 30 degrees
        for finger in range(5):
            axes = [binds[1 + 3 * finger + k, :3, :3].T[:, 0] for k in range(3)]
            assert min(axes[0] @ axes[1], axes[1] @ axes[2]) > np.cos(np.radians(30)), (side, finger)
    assert len(set(leaves)) == 42 and "hand_r" in leaves and "index_tip_l" in leaves


@pytest.mark.parametrize("naming", ["cgen", "unreal", "mixamo"])
def test_naming_presets_name_every_joint_uniquely(naming):
    assert naming in naming_names()
    right, left = joint_names("right", naming), joint_names("left", naming)
    assert len(set(right + left)) == 2 * len(JOINT_KEYS) == 42
    expected = {"cgen": ("R_wrist", "R_index1", "L_pinky_tip"), "unreal": ("hand_r", "index_01_r", "pinky_tip_l"),
                "mixamo": ("RightHand", "RightHandIndex1", "LeftHandPinky4")}[naming]
    assert (right[0], right[1], left[-1]) == expected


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
    assert np.array(indices.Get()).max() <= 15                          # the fingertips carry no weight
    assert binding.GetGeomBindTransformAttr().Get() == Gf.Matrix4d(1.0)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert np.array_equal(np.array(st.GetIndices()), asset.face_uv.reshape(-1))
    assert np.allclose(np.array(st.Get()), asset.uv, atol=1e-6)
    colors = np.array(mesh.GetDisplayColorPrimvar().Get())             # skin tones, lighter on the palm side
    assert colors.shape == asset.vertices.shape and (colors[:, 0] > colors[:, 1]).all() and (colors[:, 1] > colors[:, 2]).all()
    assert np.ptp(colors[:, 0]) > 0.03
    normals = np.array(mesh.GetNormalsAttr().Get())
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    assert normals.shape == asset.vertices.shape and np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)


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
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"{OBJECT}/Geom"))
    contact = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("contact")
    assert contact.GetInterpolation() == UsdGeom.Tokens.vertex
    maps = grasps[0].maps
    nearest = np.argmin(np.linalg.norm(obj.vertices[:, None] - maps.points[None], axis=2), axis=1)
    assert np.allclose(np.array(contact.Get()), maps.contact[nearest], atol=1e-6)
    colors = mesh.GetDisplayColorPrimvar()
    assert colors.GetInterpolation() == UsdGeom.Tokens.vertex and len(colors.Get()) == len(obj.vertices)
    select_sample(stage, 1)
    for path in (f"{OBJECT}/Geom", "/Root/LeftHand/LeftHandMesh"):
        material, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(path)).ComputeBoundMaterial()
        shader = material.ComputeSurfaceSource()[0]
        assert shader.GetIdAttr().Get() == "UsdPreviewSurface", path


# -- skinning read-back -----------------------------------------------------------------------


@pytest.mark.parametrize("key", [(p, ".usda") for p in PRESETS] + [("omniverse", ".usdc")], ids=lambda k: "".join(k))
def test_usdskel_skinning_reproduces_every_sample(stages, scene, hands, key):
    """Last frame: the grasp; arrival; first frame: the open approach pose; every sample."""
    preset = key[0]
    _, grasps = scene
    stage = Usd.Stage.Open(stages[key])
    for index, grasp in enumerate(grasps):
        hand = hands[grasp.side]
        select_sample(stage, index)
        last = to_internal(skinned_points(stage, grasp.side, END), preset)
        expected = posed_vertices(hand, grasp.pose, grasp.shape, grasp.trans)
        assert np.abs(last - expected).max() < MM, (index, "grasp")
        arrival = to_internal(skinned_points(stage, grasp.side, START + 24), preset)   # reached, then held
        assert np.abs(arrival - expected).max() < MM, (index, "arrival")
        first = to_internal(skinned_points(stage, grasp.side, START), preset)
        assert np.abs(first - open_vertices(hand, grasp)).max() < MM, (index, "approach")


def test_samples_differ_and_the_approach_backs_away(stages, scene, hands):
    """Guards the read-back test against a stage that shows one pose for every variant."""
    stage = Usd.Stage.Open(stages["blender", ".usda"])
    finals = []
    for index in (0, 2):
        select_sample(stage, index)
        finals.append(skinned_points(stage, "right", END))
    assert np.abs(finals[0] - finals[1]).max() > 0.01
    palm = palm_normal(hands["right"])
    assert np.linalg.norm(palm) == pytest.approx(1.0) and palm[1] < -0.8    # the palm faces -y at rest
    start, end = (skinned_points(stage, "right", t).mean(0) for t in (START, END))
    assert np.linalg.norm(start - end) == pytest.approx(APPROACH_DISTANCE, abs=0.01)


def test_left_hand_is_the_mirrored_right_with_proper_rotations(stages, hands):
    stage = Usd.Stage.Open(stages["houdini", ".usda"])
    right = np.array(stage.GetPrimAtPath("/Root/RightHand/RightHandMesh").GetAttribute("points").Get())
    select_sample(stage, 1)
    left = np.array(stage.GetPrimAtPath("/Root/LeftHand/LeftHandMesh").GetAttribute("points").Get())
    assert np.allclose(left, right * [1.0, 1.0, -1.0], atol=2e-5)
    animation = UsdSkel.Animation(stage.GetPrimAtPath("/Root/LeftHand/LeftAnimation"))
    for time in animation.GetRotationsAttr().GetTimeSamples():
        quats = animation.GetRotationsAttr().Get(time)
        assert all(abs(q.GetLength() - 1.0) < 1e-5 for q in quats)
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath("/Root/LeftHand/LeftSkeleton"))
    assert all(m.ExtractRotationMatrix().GetDeterminant() == pytest.approx(1.0, abs=1e-5)
               for m in skeleton.GetBindTransformsAttr().Get())


def test_per_sample_stages_each_show_their_own_sample(stages, scene, hands):
    """What Blender opens: a small stage over the main one with one sample selected, its
    metadata copied (a sublayer's is not composed); and shot.usda, which selects sample 0."""
    _, grasps = scene
    folder = Path(stages["omniverse", ".usda"]).parent
    for index, grasp in enumerate(grasps):
        path = folder / "samples" / f"sample_{index:03d}.usda"
        assert path.stat().st_size < 2000
        stage = Usd.Stage.Open(str(path))
        assert stage.GetCompositionErrors() == []
        assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
        assert stage.GetEndTimeCode() == END
        assert stage.GetRootLayer().customLayerData["cgen"]["sample"] == index
        points = to_internal(skinned_points(stage, grasp.side, END), "omniverse")
        expected = posed_vertices(hands[grasp.side], grasp.pose, grasp.shape, grasp.trans)
        assert np.abs(points - expected).max() < MM, index
    shot = Usd.Stage.Open(str(folder / "shot.usda"))
    assert shot.GetPrimAtPath("/Root").GetVariantSet("sample").GetVariantSelection() == "sample_000"


def test_lift_carries_the_object_with_the_hand(tmp_path, scene, hands):
    """With lift frames the hand rises with the object after the grasp, as if it were parented."""
    obj, grasps = scene
    path = tmp_path / "stage.usda"
    export_stage(path, obj, grasps[:1], hands, "houdini", lift_frames=12)
    stage = Usd.Stage.Open(str(path))
    lifted, arrival = START + 24 + 12, START + 24
    assert stage.GetEndTimeCode() == lifted + 12
    grasped = posed_vertices(hands["right"], grasps[0].pose, grasps[0].shape, grasps[0].trans)
    rise = LIFT_DISTANCE * np.array([0.0, 1.0, 0.0])
    assert np.abs(skinned_points(stage, "right", arrival) - grasped).max() < MM
    assert np.abs(skinned_points(stage, "right", END + 12) - (grasped + rise)).max() < MM
    cache = UsdGeom.XformCache()
    for time, offset in ((arrival, 0.0), (lifted, LIFT_DISTANCE), (lifted + 12, LIFT_DISTANCE)):
        cache.SetTime(time)
        moved = np.array(cache.GetLocalToWorldTransform(stage.GetPrimAtPath(f"{OBJECT}/Geom")).ExtractTranslation())
        assert np.allclose(moved, [0.0, offset, 0.0], atol=1e-6), time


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


# -- two-hand pairs ---------------------------------------------------------------------------


def test_a_pair_is_one_sample_with_both_hands_and_skins_back(tmp_path, scene, hands):
    """A two-hand pair (a right and a left grasp sharing ``sample``) is one variant showing both
    hands, beside one-hand samples; UsdSkel's skinning gives both hands back within 1 mm."""
    obj, grasps = scene
    generator = torch.Generator().manual_seed(5)
    right, left = _random_grasps(hands["right"], 1, generator)[0], _random_grasps(hands["left"], 1, generator)[0]
    left.trans = left.trans * [-1, 1, 1]                          # the other side of the sphere
    right.sample = left.sample = 1
    samples = [grasps[0], right, left, grasps[1]]                 # one hand, a pair, one hand
    path = tmp_path / "stage.usda"
    export_stage(path, obj, samples, hands, "blender", sample_stages=True)
    stage = Usd.Stage.Open(str(path))
    assert validation_errors(stage) == []
    names = stage.GetPrimAtPath("/Root").GetVariantSet("sample").GetVariantNames()
    assert names == ["sample_000", "sample_001", "sample_002"]
    assert sorted(p.name for p in (tmp_path / "samples").iterdir()) == [f"{n}.usda" for n in names]
    select_sample(stage, 1)
    assert stage.GetPrimAtPath(SIDES["right"]).IsActive() and stage.GetPrimAtPath(SIDES["left"]).IsActive()
    for grasp in (right, left):
        got = to_internal(skinned_points(stage, grasp.side, END), "blender")
        expected = posed_vertices(hands[grasp.side], grasp.pose, grasp.shape, grasp.trans)
        assert np.abs(got - expected).max() < MM, grasp.side
    select_sample(stage, 2)                                        # the sample after the pair: its own hand only
    assert stage.GetPrimAtPath(SIDES["left"]).IsActive() and not stage.GetPrimAtPath(SIDES["right"]).IsActive()
    got = to_internal(skinned_points(stage, "left", END), "blender")
    assert np.abs(got - posed_vertices(hands["left"], grasps[1].pose, grasps[1].shape, grasps[1].trans)).max() < MM
