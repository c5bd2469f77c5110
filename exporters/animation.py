"""Export targets and the animation every exporter writes: approach, grasp, lift, hold.

An export target (``presets/export/<name>.json``, or a dict) names the up axis and units a
DCC wants, the timeline and the joint naming; :func:`resolve_settings` checks it. A sample's
animation, in the tool's metres and Y-up axes: frame 1 holds the open approach pose (the
fingers open, the hand backed off 10 cm against its palm normal), frame ``1 +
approach_frames`` the grasp; with ``lift_frames`` hand and object then rise 10 cm together,
and the last pose is held for ``hold_frames``. Joint rotations are slerped and positions
lerped with an ease-in-out timing; only frames where something moves are keyed
(:func:`keyed_frames`): players hold the last key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import NUM_JOINTS, POSE_DIM
from cgen_tool.core.presets import load_preset
from cgen_tool.core.rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_axis_angle, slerp
from cgen_tool.core.sequence import HandTrack
from cgen_tool.core.types import Grasp
from exporters.rig import DEFAULT_NAMING, Rig, build_rig, joint_names

if TYPE_CHECKING:   # exporters take hand models from their caller and never import the hand layer
    from cgen_tool.hand.model import HandModel

START_FRAME = 1                 # Blender's and Maya's first frame
APPROACH_DISTANCE = 0.10        # metres the open hand stands back from the grasp
LIFT_DISTANCE = 0.10            # metres hand and object rise over the lift
UP = np.array([0.0, 1.0, 0.0])  # the tool's up axis
LENGTH_QUANTUM_M = 1e-5         # what lengths are rounded to in text files: 0.01 mm
# +90 degrees about X: the internal +Y (up) becomes +Z.
_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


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
    """One hand's keyed animation (a grasp's, or a sequence track's), in internal metres and axes."""

    shape: np.ndarray           # [S] the hand shape
    rig: Rig                    # its skeleton
    rest_vertices: np.ndarray   # [V, 3] rest geometry of that shape
    frames: np.ndarray          # [K] the time codes that get a sample
    rotations: np.ndarray       # [K, 16, 3, 3] MANO local rotations per keyed frame
    roots: np.ndarray           # [K, 3] the wrist joint's position per keyed frame


def _matrices(pose: np.ndarray) -> np.ndarray:
    """``[..., 48]`` MANO-layout axis-angle -> ``[..., 16, 3, 3]`` local rotations."""
    values = torch.as_tensor(pose, dtype=torch.float64)
    return axis_angle_to_matrix(values.reshape(*values.shape[:-1], NUM_JOINTS, 3)).numpy()


def quaternions(matrices: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` -> ``[..., 4]`` unit quaternions (w, x, y, z)."""
    return matrix_to_quaternion(torch.as_tensor(matrices, dtype=torch.float64)).numpy()


def palm_normal(hand: HandModel) -> np.ndarray:
    """Unit vector out of the palm at rest: the mean palmar axis of the four knuckles.

    Taken from the anatomical joint frames rather than a cross product of joint positions,
    so the mirrored left hand gets its own (reflected) normal without a sign rule.
    """
    axes = hand.asset.joint_frames[[1, 4, 7, 10], :, 2].mean(0)
    return axes / np.linalg.norm(axes)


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
    grasp_q = quaternions(grasp_rotations)
    open_q = quaternions(_matrices(np.concatenate([grasp.pose[:3], open_pose[3:]])))
    grasp_root = rest_joints[0] + grasp.trans
    open_root = grasp_root - APPROACH_DISTANCE * (grasp_rotations[0] @ palm_normal(hand))
    steps = [_ease(k / settings.approach_frames) for k in range(settings.approach_frames + 1)]
    quats = np.stack([slerp(open_q, grasp_q, t) for t in steps] + [grasp_q] * settings.lift_frames)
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


def check_open_pose(open_pose: np.ndarray | None) -> np.ndarray:
    if open_pose is None:
        return np.zeros(POSE_DIM)
    values = np.asarray(open_pose, np.float64).reshape(-1)
    if values.size != POSE_DIM or not np.isfinite(values).all():
        raise CgenError(f"open_pose must hold {POSE_DIM} finite values (MANO layout)")
    return values


def track_sample(track: HandTrack, hand: HandModel) -> HandSample:
    """One hand of a two-hand sequence as a :class:`HandSample`: keyed at every frame the hand
    is present (frame ``k`` of the sequence is time code ``START_FRAME + k``), with the rig
    and rest geometry of its first present frame's shape (a stage binds one shape a hand)."""
    frames = np.flatnonzero(track.present)
    shape = np.asarray(track.shape[frames[0]], np.float64)
    rest_vertices, rest_joints = (t[0].double().numpy() for t in hand.rest(torch.as_tensor(shape, dtype=hand.dtype)[None]))
    rig = build_rig(rest_joints, rest_vertices[hand.asset.tip_vertices], hand.asset.joint_frames)
    rotations = _matrices(np.asarray(track.pose, np.float64)[frames])
    return HandSample(shape, rig, rest_vertices, START_FRAME + frames, rotations,
                      rest_joints[0] + np.asarray(track.trans, np.float64)[frames])
