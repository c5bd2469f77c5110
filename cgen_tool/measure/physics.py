"""The drop test: does a static hand hold an object under gravity (pybullet)?

ObMan/GraspTTA's simulation protocol (docs/architecture.md links it to the metric
definitions): the hand a static concave mesh, the object a convex decomposition falling
into it. A simulation that fails counts as :data:`FAILED_SIMULATION_CM`, as in the
papers, and says why: :attr:`DropTest.failure` and a :class:`CgenWarning`. The six-direction
hold test (:func:`hold_test`) makes each hand part a static mesh of its own, so that every
part touching the object keeps its contacts (:func:`static_hand`), and corrects penetration
more gently (:data:`HOLD_CONTACT_ERP`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cgen_tool.core.errors import CgenWarning
from cgen_tool.measure.metrics import M_TO_CM

FAILED_SIMULATION_CM = 10.0
GRAVITY = (0.0, -9.8, 0.0)   # m/s²: the scene frame is Y-up
DROP_STEPS = 35              # the papers' horizon: 35 steps of 1/240 s, about 0.146 s
SOLVER_ITERATIONS = 150      # the papers' constraint solver iterations a step
# V-HACD as built into pybullet voxelises with at least 64 cells across the shortest side
# of the bounding box, whatever its `resolution` (which can only raise the count): a 3 cm
# thick torus took 10 s. The object is therefore decomposed with its bounding box
# stretched to a cube of this side (metres), at most 64³ voxels and about a second, and
# the hulls are scaled back by pybullet (an axis scaling keeps a convex hull convex).
_VHACD_BOX_M = 0.1
_VHACD_RESOLUTION = 10_000  # the smallest V-HACD accepts: never adds voxels


def _pybullet() -> Any:
    """pybullet, imported on first use: its import prints a build-time banner on stderr,
    which would break the one-line errors of every command that merely imports this module."""
    import pybullet

    return pybullet


@contextlib.contextmanager
def silenced_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null (V-HACD prints its progress from C)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class DropTest:
    """The simulation test for one object, decomposed into convex parts once, so that each
    hand tested against it costs only the stepping (see :func:`simulation_displacement`
    for the protocol). Use as a context manager, or call :meth:`close`."""

    def __init__(self, object_vertices: np.ndarray, object_faces: np.ndarray):
        self._dir = tempfile.TemporaryDirectory(prefix="cgen_sim_")
        self.decomposed: str | None = None
        self.failure: str | None = None     # why the last simulation counted as failed, if it did
        try:
            self._decompose(object_vertices, object_faces)
        except BaseException:
            self._dir.cleanup()
            raise

    def _decompose(self, object_vertices: np.ndarray, object_faces: np.ndarray) -> None:
        """The object centred on its centre of mass and split into convex parts, in the temporary folder."""
        mesh = trimesh.Trimesh(np.asarray(object_vertices, np.float64), np.asarray(object_faces, np.int64), process=True)
        if len(mesh.faces) == 0:
            return
        # The body's origin is put at the centre of mass, so its base position is the COM.
        self.com = np.asarray(mesh.center_mass if mesh.is_volume else mesh.centroid, dtype=np.float64)
        centred = np.asarray(mesh.vertices) - self.com
        self.scale = np.ptp(centred, axis=0) / _VHACD_BOX_M
        if np.any(self.scale <= 0.0):
            return                                  # flat: no volume to simulate
        source, target = Path(self._dir.name) / "object.obj", Path(self._dir.name) / "object_vhacd.obj"
        lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in centred / self.scale]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces)]
        source.write_text("\n".join(lines) + "\n")
        pybullet = _pybullet()
        client = pybullet.connect(pybullet.DIRECT)
        try:
            with silenced_stdout():
                pybullet.vhacd(str(source), str(target), str(Path(self._dir.name) / "vhacd.log"),
                               resolution=_VHACD_RESOLUTION, physicsClientId=client)
            if target.exists() and target.stat().st_size > 0:
                self.decomposed = str(target)
            else:
                self.failure = "V-HACD wrote no convex decomposition of the object"
                warnings.warn(f"{self.failure}; every drop test on it counts as {FAILED_SIMULATION_CM:g} cm",
                              CgenWarning)
        finally:
            pybullet.disconnect(physicsClientId=client)

    def __enter__(self) -> "DropTest":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._dir.cleanup()

    def displacement(self, hand_vertices: np.ndarray, hand_faces: np.ndarray, steps: Sequence[int] = (DROP_STEPS,),
                     gravity: tuple[float, float, float] = GRAVITY,
                     stop_above: float = float("inf")) -> list[float]:
        """Displacement (cm) of the centre of mass after each horizon in ``steps`` (ascending,
        in 1/240 s steps); once one exceeds ``stop_above`` the run stops and the later ones
        read NaN. A failed simulation reads :data:`FAILED_SIMULATION_CM` at every horizon."""
        return self.displacements(hand_vertices, hand_faces, [gravity], steps, stop_above)[0]

    def displacements(self, hand_vertices: np.ndarray, hand_faces: np.ndarray,
                      gravities: Sequence[tuple[float, float, float]], steps: Sequence[int] = (DROP_STEPS,),
                      stop_above: float = float("inf"), hand_parts: np.ndarray | None = None,
                      contact_erp: float | None = None, hulls: bool = False,
                      solver_iterations: int = SOLVER_ITERATIONS) -> list[list[float]]:
        """:meth:`displacement` under each of ``gravities`` in turn, the object dropped afresh
        each time into the one hand: the hand's collision mesh is built once for all of them.
        With ``hand_parts`` (``[Vh]`` a part index per hand vertex) each part is a static body
        of its own (:func:`static_hand`; with ``hulls``, its convex hull); without, the hand is
        one. ``contact_erp``: the share of a contact's penetration the engine corrects each step
        (None: pybullet's default); ``solver_iterations``: how many times a step the engine's
        constraint solver iterates."""
        if self.decomposed is None:
            self.failure = self.failure or "the object has no volume to simulate"
            return [[FAILED_SIMULATION_CM] * len(steps) for _ in gravities]
        pybullet = _pybullet()
        client = pybullet.connect(pybullet.DIRECT)
        try:
            pybullet.setPhysicsEngineParameter(numSolverIterations=solver_iterations, fixedTimeStep=1.0 / 240.0,
                                               physicsClientId=client)
            if contact_erp is not None:
                pybullet.setPhysicsEngineParameter(contactERP=contact_erp, physicsClientId=client)
            static_hand(pybullet, client, hand_vertices, hand_faces, hand_parts, hulls)
            object_shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=self.decomposed,
                                                         meshScale=self.scale.tolist(), physicsClientId=client)
            return [self._drop(pybullet, client, object_shape, g, steps, stop_above) for g in gravities]
        except Exception as exc:   # pybullet's own errors: a hand mesh it cannot take
            self.failure = f"{exc.__class__.__name__}: {exc}"
            warnings.warn(f"drop test failed ({self.failure}); counted as {FAILED_SIMULATION_CM:g} cm", CgenWarning)
            return [[FAILED_SIMULATION_CM] * len(steps) for _ in gravities]
        finally:
            pybullet.disconnect(physicsClientId=client)

    def _drop(self, pybullet: Any, client: int, object_shape: int, gravity: tuple[float, float, float],
              steps: Sequence[int], stop_above: float) -> list[float]:
        """One run: a fresh object body released at rest under ``gravity``, removed afterwards."""
        pybullet.setGravity(*gravity, physicsClientId=client)
        body = pybullet.createMultiBody(baseMass=1.0, baseCollisionShapeIndex=object_shape,
                                        basePosition=self.com.tolist(), physicsClientId=client)
        pybullet.changeDynamics(body, -1, lateralFriction=3.0, restitution=0.5, physicsClientId=client)
        start = np.array(pybullet.getBasePositionAndOrientation(body, physicsClientId=client)[0])
        out, done = [], 0
        for horizon in steps:
            if out and not out[-1] <= stop_above:    # moved too far (or stopped): no need to go on
                out.append(float("nan"))
                continue
            for _ in range(horizon - done):
                pybullet.stepSimulation(physicsClientId=client)
            done = horizon
            end = np.array(pybullet.getBasePositionAndOrientation(body, physicsClientId=client)[0])
            out.append(float(np.linalg.norm(end - start) * M_TO_CM))
        pybullet.removeBody(body, physicsClientId=client)
        return out


def static_hand(pybullet: Any, client: int, vertices: np.ndarray, faces: np.ndarray,
                parts: np.ndarray | None = None, hulls: bool = False) -> list[int]:
    """The hand as static concave meshes (mass 0, friction 3, restitution 0) in ``client``: one
    body, or with ``parts`` (``[V]`` a part index per vertex) one body per part, each face in
    the body of its first vertex. With ``hulls`` each part's body is instead the convex hull of
    the vertices labelled with it: Bullet collides two convex shapes many times faster than a
    convex shape and a triangle mesh (a hand of 16 parts: the stand-in of :func:`hold_test`).
    Returns the bodies.

    Bullet keeps one contact manifold of at most four points between two bodies, so a hand
    that is one body touches the object at four points however much of it touches: a hand
    wrapped round a capsule with eleven parts on it gets four points as one body, 44 (on all
    eleven) as sixteen. The papers' drop test uses one body; the hold test one per part."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    vertex_parts = np.zeros(len(vertices), np.int64) if parts is None else np.asarray(parts)
    face_parts = vertex_parts[faces[:, 0]]
    bodies = []
    for part in np.unique(face_parts):
        if hulls:   # pybullet hulls the points of a mesh shape given without indices
            shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=vertices[vertex_parts == part].tolist(),
                                                  physicsClientId=client)
        else:
            used, local = np.unique(faces[face_parts == part], return_inverse=True)
            shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=vertices[used].tolist(),
                                                  indices=local.reshape(-1).tolist(),
                                                  flags=pybullet.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=client)
        body = pybullet.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, physicsClientId=client)
        pybullet.changeDynamics(body, -1, lateralFriction=3.0, restitution=0.0, physicsClientId=client)
        bodies.append(body)
    return bodies


def joined_parts(parts: Sequence[np.ndarray]) -> np.ndarray:
    """``[V1 + V2 + ...]`` several hands' vertex part indices, each hand's numbered after the
    previous one's, for hands joined into one mesh (:func:`~cgen_tool.core.geometry.joined_meshes`).

    >>> joined_parts([np.array([0, 1, 1]), np.array([0, 1])]).tolist()
    [0, 1, 1, 2, 3]
    """
    offsets = np.cumsum([0] + [int(np.max(p)) + 1 for p in parts[:-1]])
    return np.concatenate([np.asarray(p) + o for p, o in zip(parts, offsets)])


def simulation_displacement(
    hand_vertices: np.ndarray,
    hand_faces: np.ndarray,
    object_vertices: np.ndarray,
    object_faces: np.ndarray,
    steps: int = DROP_STEPS,
    gravity: tuple[float, float, float] = GRAVITY,
) -> float:
    """How far the object's centre of mass moves when dropped into the static hand, in cm.

    ObMan/GraspTTA protocol, in pybullet's DIRECT mode (a private physics client per
    call, closed afterwards): 150 solver iterations, time step 1/240 s, ``gravity`` in
    m/s² (default 9.8 along -y, the scene's down axis). The hand is static (mass
    0), a concave triangle mesh, lateral friction 3, restitution 0. The object is
    dynamic, decomposed into convex parts by V-HACD (temporary files), mass 1 kg,
    lateral friction 3, restitution 0.5. After ``steps`` steps (35 ≈ 0.146 s, the
    papers' horizon; 240 = 1 s, stricter) the metric is the distance between the
    object's initial and final centre of mass. A simulation that fails (or an object
    with no volume) counts as 10 cm, as in the papers. To test many hands against one
    object, use :class:`DropTest` directly.

    Args:
        hand_vertices: ``[Vh, 3]`` metres. hand_faces: ``[Fh, 3]``.
        object_vertices: ``[Vo, 3]`` metres. object_faces: ``[Fo, 3]``.
        steps: number of 1/240 s steps.
        gravity: gravity vector, m/s².
    """
    with DropTest(object_vertices, object_faces) as test:
        return test.displacement(hand_vertices, hand_faces, (steps,), gravity)[0]


# -- holding in every direction -----------------------------------------------------------

HOLD_LIMIT_CM = 2.0          # held: the object moved less than this
# The hold test's hand is one static body per part (every touching part keeps its contacts:
# :func:`static_hand`), and the engine corrects this share of a contact's penetration a step
# instead of its default. With the default, parts that squeeze from both sides shake the object
# out: a 3 cm cube between two plates that touch it, held every way as one body, moved 2.7 cm
# in 1 s with no gravity as two and was held in no direction; a box between two slabs 1 mm
# into it, in three. At 0.05 both are held every way, and a slab pressing on one side only
# still pushes the box away (3.9 cm in 1 s, against 6.2 at the default).
HOLD_CONTACT_ERP = 0.05
HOLD_STEPS = 240             # over 1 s
# The hold test's stand-in (``hold_test(..., stand_in=True)``) runs the constraint solver this
# many iterations a step. On 312 grasps the model generated for 26 validation objects (two of each
# family; grasps 9-20 of each, scored as the selection scores them with DOWN_WEIGHT 2), telling
# those the test holds in all six directions from the others, the mean AUC within an object is
# 0.84 at 20 iterations, 0.85 at 50 and 0.82 at 10 (along down: 0.82, 0.81, 0.80), at 0.39 s of
# CPU a grasp against 0.51 and, over half the horizon, 0.21. Halving the horizon at 20 or 50 costs
# about 0.04 of either AUC.
STAND_IN_SOLVER_ITERATIONS = 20
_HOLD_CHECKS = tuple(range(24, HOLD_STEPS + 1, 24))   # every 0.1 s: a dropped object stops the run early
# Gravity directions in the scene frame (Y-up): the object's own down first, then up, then sideways.
HOLD_DIRECTIONS = {"-y": (0.0, -1.0, 0.0), "+y": (0.0, 1.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+x": (1.0, 0.0, 0.0),
                   "-z": (0.0, 0.0, -1.0), "+z": (0.0, 0.0, 1.0)}
# ... and gravity along each, m/s² (as strong as GRAVITY)
HOLD_GRAVITIES = {name: tuple(-GRAVITY[1] * np.asarray(d)) for name, d in HOLD_DIRECTIONS.items()}


@dataclass(frozen=True)
class HoldTest:
    """How far the object moved with gravity along each of :data:`HOLD_DIRECTIONS` in turn (cm,
    after 1 s, or when it had passed :data:`HOLD_LIMIT_CM` and the run stopped)."""

    displacement_cm: dict[str, float]

    @property
    def held(self) -> dict[str, bool]:
        return {d: value < HOLD_LIMIT_CM for d, value in self.displacement_cm.items()}

    @property
    def directions_held(self) -> int:
        return sum(self.held.values())

    @property
    def held_down(self) -> bool:
        return self.held["-y"]


def _moved(readings: list[float]) -> float:
    """The last reading a run took (a run that stopped early reads NaN after the stop)."""
    taken = [r for r in readings if not np.isnan(r)]
    return taken[-1]


def hold_test(drop: DropTest, hand_vertices: np.ndarray, hand_faces: np.ndarray, hand_parts: np.ndarray | None,
              directions: Sequence[str] = tuple(HOLD_DIRECTIONS), stand_in: bool = False) -> HoldTest:
    """The six-direction hold test (the drop test's protocol, 1 s per direction, but a static body
    per part and :data:`HOLD_CONTACT_ERP`) of one hand, or of several joined: ``hand_parts``
    ``[Vh]`` a part index per vertex (different hands' parts numbered apart), or None for one body.
    With ``stand_in`` each part is the convex hull of its vertices (:func:`static_hand`'s
    ``hulls``) and the engine iterates less (:data:`STAND_IN_SOLVER_ITERATIONS`): not the test,
    but one that predicts it at about a twenty-fifth of the cost (0.4 s of CPU a grasp against
    10), cheaply enough to rank candidates (:data:`STAND_IN_SOLVER_ITERATIONS` says how well)."""
    runs = drop.displacements(hand_vertices, hand_faces, [HOLD_GRAVITIES[name] for name in directions], _HOLD_CHECKS,
                              stop_above=HOLD_LIMIT_CM, hand_parts=hand_parts, contact_erp=HOLD_CONTACT_ERP,
                              hulls=stand_in,
                              solver_iterations=STAND_IN_SOLVER_ITERATIONS if stand_in else SOLVER_ITERATIONS)
    return HoldTest({name: _moved(readings) for name, readings in zip(directions, runs)})
