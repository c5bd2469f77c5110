"""GRAB import, on tiny synthetic files in GRAB's layout and a synthetic MANO pickle.

The scene is built in the object's frame (a sphere touching the palm), then put into a
GRAB world frame the way GRAB poses things: the object with its row-vector convention
``world = v @ R(a) + t`` and the hand as MANO with the subject template as v_template.
The checks skin the stored parameters and compare with GRAB's world hand carried back
by the inverse object pose, computed independently of the importer.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from cli_run import assert_one_line_error, run_cli
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from synthetic_mano import mano_forward

from cgen_tool.contact.maps import contact_from_distance
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import bounding_box_centre
from cgen_tool.synth.grab import ImportSettings, import_grab, read_sequence, select_frames
from cgen_tool.hand.model import HandModel
from cgen_tool.learn.maps_build import build_maps_cache, read_object_grasps
from cgen_tool.hand.mano import load_mano_asset

SPHERE_OFFSET = np.array([0.012, -0.02, 0.007])   # the object's frame is not centred on it
RADIUS = 0.03
PALMAR = np.array([0.0, -1.0, 0.0])               # the synthetic MANO hand's palm normal at rest
TOUCH_MM = 5.0


def _row_rotation(axis_angle: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(axis_angle).as_matrix()


def _grab_object_world(v: np.ndarray, orient: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """GRAB's ObjectModel: ``v @ R(orient) + transl``."""
    return v @ _row_rotation(orient) + transl


def _grab_object_frame(world: np.ndarray, orient: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_grab_object_world`."""
    return (world - transl) @ _row_rotation(orient).T


class Scene:
    """The MANO data, one subject template per subject, and the object mesh."""

    def __init__(self, root: Path, mano: dict):
        self.root, self.mano = root, mano
        self.sphere = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
        self.sphere.apply_translation(SPHERE_OFFSET)
        self.mesh_rel = "tools/object_meshes/contact_meshes/sphere.ply"
        (root / self.mesh_rel).parent.mkdir(parents=True, exist_ok=True)
        self.sphere.export(root / self.mesh_rel)
        self.templates: dict[str, np.ndarray] = {}

    def template(self, subject: str, betas: np.ndarray, noise_m: float = 0.0) -> str:
        m = self.mano
        vtemp = m["v_template"] + m["shapedirs"] @ betas
        vtemp = vtemp + np.random.default_rng(1).normal(0, noise_m, vtemp.shape)
        rel = f"tools/subject_meshes/male/{subject}_rhand.ply"
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(vtemp, m["f"].astype(np.int64), process=False).export(self.root / rel)
        self.templates[subject] = vtemp
        return rel

    def hand(self, subject: str, pose48: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """GRAB's hand: MANO with the subject template as v_template and zero betas."""
        m = {**self.mano, "v_template": self.templates[subject]}
        return mano_forward(m, pose48, np.zeros(m["shapedirs"].shape[-1]), trans)[0]

    def touching_pose(self, subject: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """A hand pose and translation, in the object's frame, with the palm on the sphere."""
        rng = np.random.default_rng(seed)
        pose = np.concatenate([Rotation.random(random_state=seed).as_rotvec(), rng.normal(0, 0.15, 45)])
        verts = self.hand(subject, pose, np.zeros(3))
        palm = verts[self.mano["weights"].argmax(1) == 0]
        normal = _row_rotation(pose[:3]) @ PALMAR
        contact_point = palm[np.argmax(palm @ normal)]
        centre = SPHERE_OFFSET
        trans = centre - normal * (RADIUS + 0.001) - contact_point
        return pose, trans

    def to_world(self, subject: str, pose: np.ndarray, trans: np.ndarray, orient: np.ndarray,
                 transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GRAB world hand parameters for a hand given in the object's frame."""
        rot_col = _row_rotation(orient).T                       # what GRAB applies to column vectors
        root = self.mano["J_regressor"].toarray()[0] @ self.templates[subject]
        g = Rotation.from_matrix(rot_col @ _row_rotation(pose[:3])).as_rotvec()
        t = rot_col @ (root + trans) + transl - root
        return np.concatenate([g, pose[3:]]), t

    def labels(self, hand_world: np.ndarray, orient: np.ndarray, transl: np.ndarray, part_id: int) -> np.ndarray:
        """Per object vertex: ``part_id`` where GRAB's world hand is within TOUCH_MM, else 0."""
        world = _grab_object_world(self.sphere.vertices, orient, transl)
        dist, _ = cKDTree(hand_world).query(world)
        return np.where(dist < TOUCH_MM / 1000, part_id, 0).astype(np.int32)

    def write_sequence(self, rel: str, subject: str, frames: list[dict], compressed: bool = True) -> Path:
        """A GRAB sequence: frames of {'pose', 'trans' (object frame), 'orient', 'transl', 'part'}."""
        template_rel = f"tools/subject_meshes/male/{subject}_rhand.ply"   # written by template()
        hand_orient, hand_transl, fullpose, contact = [], [], [], []
        self.world_hands = []
        for f in frames:
            world_pose, world_trans = self.to_world(subject, f["pose"], f["trans"], f["orient"], f["transl"])
            world_hand = self.hand(subject, world_pose, world_trans)
            self.world_hands.append(world_hand)
            hand_orient.append(world_pose[:3])
            hand_transl.append(world_trans)
            fullpose.append(world_pose[3:])
            contact.append(self.labels(world_hand, f["orient"], f["transl"], f["part"]))
        n = len(frames)
        seq = {
            "obj_name": np.array(Path(rel).stem.split("_")[0]), "sbj_id": np.array(subject),
            "gender": np.array("male"), "motion_intent": np.array("lift"), "framerate": np.array(120.0),
            "n_frames": np.array(n), "n_comps": np.array(24),
            "rhand": np.array({"params": {"global_orient": np.array(hand_orient), "transl": np.array(hand_transl),
                                          "fullpose": np.array(fullpose), "hand_pose": np.zeros((n, 24))},
                               "vtemp": template_rel}, dtype=object),
            "lhand": np.array({"params": {"global_orient": np.zeros((n, 3))}, "vtemp": "elsewhere.ply"}, dtype=object),
            "object": np.array({"params": {"global_orient": np.array([f["orient"] for f in frames]),
                                           "transl": np.array([f["transl"] for f in frames])},
                                "object_mesh": self.mesh_rel}, dtype=object),
            "contact": np.array({"object": np.array(contact), "body": np.zeros((n, 10), np.int32)}, dtype=object),
        }
        path = self.root / "grab" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        (np.savez_compressed if compressed else np.savez)(path, **seq)
        return path


def _frame(scene: Scene, subject: str, seed: int, part: int = 41, away: float = 0.0) -> dict:
    pose, trans = scene.touching_pose(subject, seed)
    orient = Rotation.random(random_state=100 + seed).as_rotvec()
    transl = np.random.default_rng(200 + seed).normal(0, 0.5, 3)
    return {"pose": pose, "trans": trans + np.array([0.0, away, 0.0]), "orient": orient, "transl": transl,
            "part": part}


@pytest.fixture(scope="module")
def grab(tmp_path_factory: pytest.TempPathFactory, mano_data: dict) -> dict:
    """GRAB/grab/s1/sphere_lift.npz (4 frames: touch, far, touch, left hand only),
    GRAB/grab/s2/sphere_pass_1.npz (2 touches, a template off MANO's shape space),
    GRAB/grab/s1/cube_lift.npz (no contact: no cube file)."""
    root = tmp_path_factory.mktemp("GRAB")
    scene = Scene(root, mano_data)
    rng = np.random.default_rng(0)
    scene.template("s1", rng.normal(0, 1.0, 10))
    scene.template("s2", rng.normal(0, 1.0, 10), noise_m=0.0005)
    a = [_frame(scene, "s1", 1), _frame(scene, "s1", 2, away=0.3), _frame(scene, "s1", 3), _frame(scene, "s1", 4, part=26)]
    scene.write_sequence("s1/sphere_lift.npz", "s1", a)
    hands_a = scene.world_hands
    b = [_frame(scene, "s2", 5, part=22), _frame(scene, "s2", 6)]
    scene.write_sequence("s2/sphere_pass_1.npz", "s2", b, compressed=False)
    hands_b = scene.world_hands
    scene.write_sequence("s1/cube_lift.npz", "s1", [_frame(scene, "s1", 7, away=0.3)])
    return {"root": root, "scene": scene, "frames": {"s1": a, "s2": b}, "world_hands": {"s1": hands_a, "s2": hands_b}}


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory, grab: dict, mano_dir: Path) -> dict:
    out = tmp_path_factory.mktemp("out")
    summary = import_grab(grab["root"], mano_dir, out, ImportSettings(stride=1, min_contact=5))
    return {"out": out, "summary": summary}


def test_the_scene_touches_in_grab_world(grab: dict):
    """The synthetic data itself: GRAB's world hand touches GRAB's world object, or not."""
    counts = {s: [(grab["scene"].labels(h, f["orient"], f["transl"], 1) > 0).sum()
                  for h, f in zip(grab["world_hands"][s], grab["frames"][s])] for s in ("s1", "s2")}
    assert min(counts["s1"][0], counts["s1"][2], counts["s1"][3], *counts["s2"]) >= 5, counts
    assert counts["s1"][1] == 0, counts


def test_import_writes_one_file_per_touched_object(imported: dict):
    out, summary = imported["out"], imported["summary"]
    assert sorted(p.name for p in out.glob("*.npz")) == ["sphere.npz"]
    record = json.loads((out / "grab_import.json").read_text())
    assert record["format"] == "cgen-grab-import/1" and record["summary"] == asdict(summary)
    assert record["params_layout"].startswith("pose[48] (MANO axis-angle) | betas[10]")
    assert summary.sequences == 3 and summary.frames == 7
    assert summary.objects == {"sphere": 4} and summary.grasps == 4
    assert summary.skipped_sequences == ["s1/cube_lift"]
    with np.load(out / "sphere.npz", allow_pickle=False) as data:
        assert str(data["name"]) == "sphere" and str(data["hand"]) == "mano" and str(data["side"]) == "right"
        assert data["points"].shape == (2048, 3) and data["normals"].shape == (2048, 3)
        assert data["params"].shape == (4, 48 + 10 + 3) and data["params"].dtype == np.float32
        # Frames without right-hand contact are skipped: s1's frame 1 (hand away), frame 3 (left hand only).
        assert data["templates"].tolist() == ["grab:s1/sphere_lift#0", "grab:s1/sphere_lift#2",
                                              "grab:s2/sphere_pass_1#0", "grab:s2/sphere_pass_1#1"]
        assert data["subjects"].tolist() == ["s1", "s1", "s2", "s2"]
        # Points in the mesh's own frame (not centred): on the sphere around its offset centre.
        np.testing.assert_allclose(np.linalg.norm(data["points"] - SPHERE_OFFSET, axis=1), RADIUS, atol=1e-3)
        np.testing.assert_allclose(np.einsum("ij,ij->i", data["normals"], data["points"] - SPHERE_OFFSET) > 0, True)


def _stored_hands(out: Path, mano_dir: Path) -> tuple[HandModel, object]:
    hand = HandModel(load_mano_asset(mano_dir, "right"), dtype=torch.float64)
    with np.load(out / "sphere.npz") as data:
        p = torch.as_tensor(data["params"], dtype=torch.float64)
    return hand, hand.skin(p[:, :48], p[:, 48:58], p[:, 58:])


def test_stored_hand_is_grabs_hand_in_the_object_frame(imported: dict, grab: dict, mano_dir: Path, mano_data: dict):
    hand, posed = _stored_hands(imported["out"], mano_dir)
    n = len(mano_data["v_template"])
    expected = []
    for subject, kept in (("s1", (0, 2)), ("s2", (0, 1))):
        for k in kept:
            f = grab["frames"][subject][k]
            expected.append(_grab_object_frame(grab["world_hands"][subject][k], f["orient"], f["transl"]))
    stored = posed.vertices[:, :n].numpy()
    # s1's template lies in MANO's shape space: the hand is GRAB's, exactly.
    np.testing.assert_allclose(stored[:2], expected[0:2], atol=1e-5)
    # s2's template does not (0.5 mm noise): the best-fitting shape, close to it.
    assert np.abs(stored[2:] - np.stack(expected[2:])).max() < 0.004
    assert 0.5 < imported["summary"].subjects[str(grab["root"] / "tools/subject_meshes/male/s2_rhand.ply")] < 1.5


def test_wrist_stays_where_grab_had_it(imported: dict, grab: dict, mano_dir: Path, mano_data: dict):
    _, posed = _stored_hands(imported["out"], mano_dir)
    regressor = mano_data["J_regressor"].toarray()
    for row, k in ((2, 0), (3, 1)):   # s2: a template off the shape space
        f = grab["frames"]["s2"][k]
        world_pose, world_trans = grab["scene"].to_world("s2", f["pose"], f["trans"], f["orient"], f["transl"])
        root_world = regressor[0] @ grab["scene"].templates["s2"] + world_trans
        root = _grab_object_frame(root_world, f["orient"], f["transl"])
        np.testing.assert_allclose(posed.joint_positions[row, 0].numpy(), root, atol=1e-5)


def test_maps_cache_from_the_import(imported: dict, mano_dir: Path, tmp_path: Path):
    cache = build_maps_cache(imported["out"], tmp_path / "cache.npz", mano_dir=mano_dir)
    assert len(cache) == 4 and cache.n_points == 2048
    # Contact as defined (ContactOpt) from the exact distance to each stored hand's mesh. The
    # cache's part SDFs are built at each subject's own shape: within 2 cm of the hand they
    # are off by about 0.03 on average here, where SDFs at the mean shape are off by 0.07.
    hand, posed = _stored_hands(imported["out"], mano_dir)
    faces = hand.faces.numpy().astype(np.uint32)
    objects = list(read_object_grasps(imported["out"]))   # in the object's frame, as imported
    errors = []
    for k in range(4):
        points = objects[cache.object_id[k]][1]
        np.testing.assert_allclose(cache.points[k], points - bounding_box_centre(points), atol=1e-6)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(posed.vertices[k].numpy().astype(np.float32)), o3d.core.Tensor(faces))
        distance = scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        exact = contact_from_distance(torch.as_tensor(distance)).numpy()
        near = distance < 0.02
        assert exact.max() > 0.75 and near.sum() > 50, k             # each grasp touches the sphere
        errors.append(np.abs(cache.contact[k][near] - exact[near]))
    assert np.concatenate(errors).mean() < 0.05
    with pytest.raises(CgenError, match="MANO grasps") as err:
        build_maps_cache(imported["out"], tmp_path / "cache2.npz")
    assert "\n" not in str(err.value)


def test_maps_cache_refuses_mixed_hands(imported: dict, mano_dir: Path, tmp_path: Path):
    (tmp_path / "sphere.npz").write_bytes((imported["out"] / "sphere.npz").read_bytes())
    np.savez(tmp_path / "other.npz", name="other", points=np.zeros((4, 3)), normals=np.zeros((4, 3)),
             params=np.zeros((1, 57)), templates=np.array(["a"]))
    with pytest.raises(CgenError, match="mixes grasps of different hands"):
        build_maps_cache(tmp_path, tmp_path / "cache.npz", mano_dir=mano_dir)


def test_frame_selection():
    counts = np.array([0, 30, 30, 4, 30, 30, 30, 30, 30, 30])
    np.testing.assert_array_equal(select_frames(counts, 5, 1, None), [1, 2, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(select_frames(counts, 5, 2, None), [2, 4, 6, 8])
    np.testing.assert_array_equal(select_frames(counts, 5, 1, 3), [1, 6, 9])      # spread, not the first three
    np.testing.assert_array_equal(select_frames(counts, 31, 1, None), [])


def test_stride_and_cap_through_the_import(grab: dict, mano_dir: Path, tmp_path: Path):
    summary = import_grab(grab["root"] / "grab", mano_dir, tmp_path, ImportSettings(stride=2, max_per_sequence=1,
                                                                                     min_contact=5))
    with np.load(tmp_path / "sphere.npz") as data:
        assert data["templates"].tolist() == ["grab:s1/sphere_lift#0", "grab:s2/sphere_pass_1#0"]
    assert summary.grasps == 2


def test_cli(monkeypatch, capsys, grab: dict, mano_dir: Path, tmp_path: Path):
    code, out, _ = run_cli(monkeypatch, capsys, "grab-import", "--help")
    assert code == 0 and "--max-per-sequence" in out and "--mano" in out
    code, out, err = run_cli(monkeypatch, capsys, "grab-import", str(grab["root"]), "--mano", str(mano_dir),
                             "--out", str(tmp_path / "out"), "--stride", "1", "--min-contact", "5")
    assert code == 0, err
    assert "grab-import" in err and "3/3" in err          # the progress bar, on stderr
    assert "4 grasps on 1 objects from 3 sequences" in out
    with np.load(tmp_path / "out" / "sphere.npz", allow_pickle=False) as data:
        assert data["params"].shape == (4, 48 + 10 + 3)
    code, _, err = run_cli(monkeypatch, capsys, "grab-import", str(grab["root"]), "--mano", str(tmp_path / "nomano"),
                           "--out", str(tmp_path / "out2"), "--no-progress")
    assert_one_line_error(code, err, "MANO_RIGHT.pkl")


# -- bad input: one-line errors ---------------------------------------------------------------
def _copy_sequence(grab: dict, tmp_path: Path) -> tuple[Path, Path]:
    """A GRAB folder with the meshes linked and one sequence to spoil."""
    root = tmp_path / "GRAB"
    (root / "grab" / "s1").mkdir(parents=True)
    (root / "tools").symlink_to(grab["root"] / "tools")
    path = root / "grab" / "s1" / "sphere_lift.npz"
    path.write_bytes((grab["root"] / "grab" / "s1" / "sphere_lift.npz").read_bytes())
    return root, path


def _rewrite(path: Path, change) -> None:
    with np.load(path, allow_pickle=True) as data:
        seq = {k: data[k] for k in data.files}
    change(seq)
    np.savez(path, **seq)


def _expect(root: Path, mano_dir: Path, tmp_path: Path, *needles: str) -> None:
    with pytest.raises(CgenError) as err:
        import_grab(root, mano_dir, tmp_path / "out")
    message = str(err.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message


def test_missing_folder(mano_dir: Path, tmp_path: Path):
    _expect(tmp_path / "nowhere", mano_dir, tmp_path, "nowhere", "GRAB folder not found")


def test_missing_mano(grab: dict, tmp_path: Path):
    _expect(grab["root"], tmp_path / "nomano", tmp_path, "MANO_RIGHT.pkl")
    with pytest.raises(CgenError, match="MANO model"):
        import_grab(grab["root"], None, tmp_path / "out")


def test_corrupt_file(grab: dict, mano_dir: Path, tmp_path: Path):
    root, path = _copy_sequence(grab, tmp_path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    _expect(root, mano_dir, tmp_path, "sphere_lift.npz", "not a readable .npz")


@pytest.mark.parametrize("change, needles", [
    (lambda s: s.pop("contact"), ("contact missing",)),
    (lambda s: s.pop("obj_name"), ("missing obj_name",)),
    (lambda s: s["object"].item()["params"].pop("transl"), ("missing object['params']['transl']",)),
    (lambda s: s["rhand"].item().pop("vtemp"), ("missing rhand['vtemp']",)),
    (lambda s: s["rhand"].item()["params"].pop("fullpose"), ("no fullpose", "24 PCA")),
    (lambda s: s["rhand"].item()["params"].update(transl=np.zeros((2, 3))), ("rhand['params']['transl']", "(2, 3)")),
    (lambda s: s["object"].item().update(object_mesh="tools/object_meshes/nothing.ply"), ("nothing.ply", "not found")),
])
def test_malformed_sequence(grab: dict, mano_dir: Path, tmp_path: Path, change, needles):
    root, path = _copy_sequence(grab, tmp_path)
    _rewrite(path, change)
    _expect(root, mano_dir, tmp_path, "sphere_lift.npz", *needles)


class _RunsShell:
    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_calling_other_code_is_refused(grab: dict, tmp_path: Path):
    root, path = _copy_sequence(grab, tmp_path)
    evil = _RunsShell()
    evil.marker = tmp_path / "ran"
    _rewrite(path, lambda s: s.update(rhand=np.array({"params": evil}, dtype=object)))
    with pytest.raises(CgenError, match="refusing to unpickle.*system") as err:
        read_sequence(path)
    assert "\n" not in str(err.value)
    assert not evil.marker.exists()
