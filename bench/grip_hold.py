"""Pilot: does the hold test's verdict change when the hand grips instead of standing still?

    python bench/grip_hold.py [GRASPS_DIR] [--validation data/synth_val] [--objects NAME ...]
        [--per-object 8] [--torque 0.3] [--close-deg 20] [--workers 2] [--out FILE.json]

The issue's hold test (:func:`cgen_tool.measure.physics.hold_test`) drops the object into a
static hand: it pushes back only where the object has sunk into it, so it holds what it cages
and nothing it would have to squeeze. A person, and DexGraspNet's simulation test, grip: the
fingers are driven towards a pose a little further closed and press with a limited force.

This measures both on the same grasps in the same run. The gripping hand is one articulated
body: the palm fixed (a concave mesh, as the static test's palm), each finger segment a link of
0.02 kg (its part's convex hull) on a revolute joint about the segment's flexion axis at its
fitted pose, driven by a position motor towards ``--close-deg`` more flexion with at most
``--torque`` N·m. The rest is the hold test's protocol: the object at rest in the hand, 1 kg,
friction 3, restitution 0.5; 1 s of gravity along each of the six axis directions in turn, the
hand afresh each time; held when the object's centre moved less than 2 cm. Gravity pulls the
object alone (a force at its centre each step), so the links' weight does not load the motors;
the links' mass keeps the engine's contacts stable (at 0.02 kg the rigid control shook objects out).

``GRASPS_DIR`` holds one ``store.write_grasp_arrays`` file per object: by default the model
report's generated grasps of the shipped model and code (``checkpoints/model_eval/<key>``); with ``--synthesised`` the validation
set's own grasps are measured instead. Prints, per object and overall, the share held in all six
directions and along down: by the static test, by the articulated hand held rigid at its fitted
pose (the control), and by the grip.

Measured (2026-12-25, the shipped model's grasps of the model report, the first 4 of each of
the eleven held-out objects, 44 grasps; held in all six / along down):

| test | all six | down |
|---|---:|---:|
| static (the issue's hold test) | 0.39 | 0.64 |
| articulated, held rigid (control) | 0.41 | 0.59 |
| grip, 0.3 N·m, 20° further closed | 0.27 | 0.59 |
| grip, 1 N·m, 10° | 0.39 | 0.61 |
| grip, 1 N·m, 30° | 0.34 | 0.52 |
| grip, 3 N·m, 10° | 0.50 | 0.64 |

A grip does not rescue the grasps that fail. A moderate one shakes objects out as often as it
holds them, and only a strong one gains 11 points: 3 N·m at every joint, some 60 N at a
fingertip 5 cm from the knuckle, near a person's strongest. What fails is mostly where the hand
is, not that it does not squeeze. The control agrees with the static test overall (0.41 against
0.39 in all six, 0.59 against 0.64 down; per object they differ by a grasp or two of four), so the
articulated model itself changes little. It costs 2-3 s of CPU a grasp for the six directions,
against 9-13 s for the static test's concave part meshes.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import sys
from pathlib import Path

import numpy as np
import pybullet
import torch
from scipy.spatial.transform import Rotation

from hold_selection import HELD_OUT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from model_report import generation_key  # noqa: E402

from cgen_tool.core.hand_layout import JOINT_PARENTS, NUM_JOINTS
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from cgen_tool.core.types import Grasp
from cgen_tool.generation.pipeline import GenerateRequest, default_model_path
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.measure import physics
from cgen_tool.synth import store as dataset

ROOT = Path(__file__).resolve().parents[1]
LINK_MASS_KG = 0.2
# The control: the articulated hand with its motors holding the fitted pose hard. Where it differs
# from the static test, the difference is the model's (convex finger segments, joints that give),
# not the grip's.
RIGID_TORQUE_NM = 50.0


def closing_axes(hand: HandModel, grasp: Grasp, posed: HandPose) -> np.ndarray:
    """``[16, 3]`` world unit axes about which each finger joint flexes (closes) at the grasp's
    pose (row 0, the wrist, unused): the local rotation's change under a small extra flexion,
    turned into the world by the parent joint's rotation."""
    pose = torch.as_tensor(grasp.pose, dtype=hand.dtype)[None]
    angles = hand.angles(pose)
    flexed = angles.clone()
    flexed[..., 0] += 1e-3
    closer = hand.pose_from_angles(pose[:, :3], flexed)
    local = axis_angle_to_matrix(pose.reshape(NUM_JOINTS, 3))
    change = matrix_to_axis_angle(axis_angle_to_matrix(closer.reshape(NUM_JOINTS, 3)) @ local.transpose(1, 2))
    world_rotations = posed.joint_rotations[0]
    axes = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        axis = world_rotations[JOINT_PARENTS[j]] @ change[j]
        axes[j] = (axis / axis.norm()).numpy()
    return axes


def gripping_hand(client: int, hand: HandModel, posed: HandPose, axes: np.ndarray) -> int:
    """The skinned hand ``posed`` (its :func:`closing_axes` ``axes``) as one articulated body (see the
    module docstring); joint ``j - 1`` is
    finger joint ``j`` of the layout, at angle 0 in the fitted pose."""
    vertices = posed.vertices[0].numpy().astype(np.float64)
    rotations = posed.joint_rotations[0].numpy().astype(np.float64)
    positions = posed.joint_positions[0].numpy().astype(np.float64)
    faces = hand.faces.numpy()
    face_parts = hand.part_labels.numpy()[faces[:, 0]]

    palm = faces[face_parts == 0]
    used, local = np.unique(palm, return_inverse=True)
    base = pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=vertices[used].tolist(),
                                         indices=local.reshape(-1).tolist(),
                                         flags=pybullet.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=client)
    shapes, link_positions, link_orientations, centres, joint_axes = [], [], [], [], []
    for j in range(1, NUM_JOINTS):
        part = np.unique(faces[face_parts == j])
        in_link = (vertices[part] - positions[j]) @ rotations[j]          # R_j^T (v - p_j), row-wise
        shapes.append(pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=in_link.tolist(),
                                                    physicsClientId=client))
        centres.append(in_link.mean(0).tolist())
        parent = JOINT_PARENTS[j]
        parent_rotation = np.eye(3) if parent == 0 else rotations[parent]
        parent_position = np.zeros(3) if parent == 0 else positions[parent]
        link_positions.append(((positions[j] - parent_position) @ parent_rotation).tolist())
        link_orientations.append(Rotation.from_matrix(parent_rotation.T @ rotations[j]).as_quat().tolist())
        joint_axes.append((rotations[j].T @ axes[j]).tolist())
    n = NUM_JOINTS - 1
    body = pybullet.createMultiBody(
        baseMass=0.0, baseCollisionShapeIndex=base,
        linkMasses=[LINK_MASS_KG] * n, linkCollisionShapeIndices=shapes, linkVisualShapeIndices=[-1] * n,
        linkPositions=link_positions, linkOrientations=link_orientations,
        linkInertialFramePositions=centres, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
        linkParentIndices=[JOINT_PARENTS[j] for j in range(1, NUM_JOINTS)],
        linkJointTypes=[pybullet.JOINT_REVOLUTE] * n, linkJointAxis=joint_axes, physicsClientId=client)
    for link in range(-1, n):
        pybullet.changeDynamics(body, link, lateralFriction=3.0, restitution=0.0, physicsClientId=client)
    return body


def grip_test(drop: physics.DropTest, hand: HandModel, grasp: Grasp, torque_nm: float, close_rad: float
              ) -> dict[str, float]:
    """Displacement (cm) of the object under each hold direction's gravity with the hand gripping;
    a run stops once the object has moved past the hold limit."""
    if drop.decomposed is None:      # no volume to simulate: failed, as the hold test counts it
        return {name: physics.FAILED_SIMULATION_CM for name in physics.HOLD_GRAVITIES}
    client = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setPhysicsEngineParameter(numSolverIterations=150, fixedTimeStep=1.0 / 240.0,
                                           contactERP=physics.HOLD_CONTACT_ERP, physicsClientId=client)
        shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=drop.decomposed,
                                              meshScale=drop.scale.tolist(), physicsClientId=client)
        posed = hand.skin_grasp(grasp)        # once: each direction builds the hand afresh from it
        axes = closing_axes(hand, grasp, posed)
        out = {}
        for name, gravity in physics.HOLD_GRAVITIES.items():
            body = gripping_hand(client, hand, posed, axes)
            joints = list(range(NUM_JOINTS - 1))
            pybullet.setJointMotorControlArray(body, joints, pybullet.POSITION_CONTROL,
                                               targetPositions=[close_rad] * len(joints),
                                               forces=[torque_nm] * len(joints), physicsClientId=client)
            thing = pybullet.createMultiBody(baseMass=1.0, baseCollisionShapeIndex=shape,
                                             basePosition=drop.com.tolist(), physicsClientId=client)
            pybullet.changeDynamics(thing, -1, lateralFriction=3.0, restitution=0.5, physicsClientId=client)
            moved = 0.0
            for step in range(1, physics.HOLD_STEPS + 1):
                at = pybullet.getBasePositionAndOrientation(thing, physicsClientId=client)[0]
                # the object's weight: 1 kg times the gravity vector, newtons
                pybullet.applyExternalForce(thing, -1, gravity, at, pybullet.WORLD_FRAME, physicsClientId=client)
                pybullet.stepSimulation(physicsClientId=client)
                if step % 24 == 0:
                    at = np.array(pybullet.getBasePositionAndOrientation(thing, physicsClientId=client)[0])
                    moved = float(np.linalg.norm(at - drop.com) * 100.0)
                    if moved >= physics.HOLD_LIMIT_CM:
                        break
            out[name] = moved
            pybullet.removeBody(thing, physicsClientId=client)
            pybullet.removeBody(body, physicsClientId=client)
        return out
    finally:
        pybullet.disconnect(physicsClientId=client)


def measure_object(task) -> dict:
    """Static and gripping hold tests of one object's grasps."""
    name, mesh, grasps, torque_nm, close_rad = task
    torch.set_num_threads(1)
    hand = HandModel.builtin("right")
    parts = hand.part_labels.numpy()
    static, rigid, grip = [], [], []
    with physics.DropTest(mesh.vertices, mesh.faces) as drop:
        for grasp in grasps:
            posed = hand.skin_grasp(grasp)
            verts = posed.vertices[0].numpy().astype(np.float64)
            static.append(physics.hold_test(drop, verts, hand.faces.numpy(), parts).displacement_cm)
            rigid.append(grip_test(drop, hand, grasp, RIGID_TORQUE_NM, 0.0))
            grip.append(grip_test(drop, hand, grasp, torque_nm, close_rad))
    return {"name": name, "static": static, "rigid": rigid, "grip": grip}


def rates(runs: list[dict[str, float]]) -> tuple[float, float]:
    """(held in all six, held along down) over a list of per-direction displacements."""
    if not runs:
        return float("nan"), float("nan")
    six = np.mean([all(v < physics.HOLD_LIMIT_CM for v in r.values()) for r in runs])
    down = np.mean([r["-y"] < physics.HOLD_LIMIT_CM for r in runs])
    return float(six), float(down)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("grasps", type=Path, nargs="?", default=None,
                        help="folder of per-object grasp files [the model report's, for this code]")
    parser.add_argument("--validation", type=Path, default=ROOT / "data" / "synth_val")
    parser.add_argument("--synthesised", action="store_true", help="measure the validation set's own grasps instead")
    parser.add_argument("--objects", nargs="*", default=list(HELD_OUT))
    parser.add_argument("--per-object", type=int, default=8)
    parser.add_argument("--torque", type=float, default=0.3, help="the motors' torque limit, N·m")
    parser.add_argument("--close-deg", type=float, default=20.0, help="how much further the motors drive each joint closed")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write the per-grasp displacements here (JSON)")
    args = parser.parse_args()

    if args.grasps is None:
        request = GenerateRequest(samples=20, seed=0)
        args.grasps = ROOT / "checkpoints" / "model_eval" / generation_key(default_model_path(), request)
    if not args.grasps.is_dir() and not args.synthesised:
        sys.exit(f"error: {args.grasps}: no generated grasps (scripts/model_report.py --work checkpoints/model_eval makes them)")
    tasks = []
    for name, mesh, synthesised in dataset.object_grasps(args.validation):
        if name not in args.objects:
            continue
        stored = dataset.read_grasp_arrays(args.grasps / dataset.file_name(name))
        grasps = synthesised if args.synthesised else ([] if stored is None else stored[0])
        grasps = [Grasp("right", g.pose, g.shape, g.trans) for g in grasps[:args.per_object]]
        if grasps:
            tasks.append((name, mesh, grasps, args.torque, np.radians(args.close_deg)))
    if not tasks:
        sys.exit("error: no grasps of the chosen objects")
    pool = cf.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"))
    results = list(pool.map(measure_object, tasks))
    pool.shutdown()

    print(f"torque {args.torque:g} N·m, {args.close_deg:g}° closed; held in all six / along down")
    tests = ("static", "rigid", "grip")
    print(f"{'object':24s} {'grasps':>6s} " + " ".join(f"{t:>13s}" for t in tests))

    def row(label: str, runs: dict[str, list]) -> str:
        cells = " ".join("{:6.2f} {:6.2f}".format(*rates(runs[t])) for t in tests)
        return f"{label:24s} {len(runs['static']):6d} {cells}"

    for r in results:
        print(row(r["name"], r))
    print(row("all", {t: [x for r in results for x in r[t]] for t in tests}))
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
