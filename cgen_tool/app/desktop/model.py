"""The desktop app's state and actions, apart from any window (Open3D's GUI examples keep
app state apart from the window the same way).

:class:`AppModel` holds the object, the samples with their keep/discard marks, the
selection, the "grasp here" region, the edits and the undo stack. Its actions run the
registry's operators (``inspect``, ``generate``, ``refine``, ``export``, ``sequence``),
the long ones in an :class:`~cgen_tool.app.desktop.jobs.OperatorWorker`; tests drive the
model without a window, and the window (:mod:`cgen_tool.app.desktop.window`) only shows it.
Every failure ends as :attr:`AppModel.message`, the one line the CLI would print.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cgen_tool.app.desktop.jobs import OperatorWorker
from cgen_tool.app.registry import Context, Operator, registry
from cgen_tool.core.errors import CgenError, error_line
from cgen_tool.core.types import Grasp, ObjectMesh

# One click away in the Asset panel: held-out objects of the library (the model never saw them).
DEMO_OBJECTS = ("pybullet/mug", "pybullet/duck", "pybullet/bunny", "pybullet/teddy", "pybullet/torus")
FINGERS = ("index", "middle", "ring", "pinky", "thumb")
FINGER_JOINTS = {"index": (0, 1, 2), "middle": (3, 4, 5), "pinky": (6, 7, 8), "ring": (9, 10, 11),
                 "thumb": (12, 13, 14)}   # rows of HandModel.angles, MANO's joint order
NUDGE_M = 0.002           # one keyboard step of the hand, metres
TURN_DEG = 5.0            # one keyboard step of its rotation
# What the Samples list sorts by: the drop test (cm, lower holds better), the penetration
# volume (cm3, lower is better) and the fingers touching the object (0 to 4, more is better).
SCORE_KEYS = {"hold": "sim_displacement_cm", "penetration": "penetration_volume_cm3",
              "fingers": "fingers_in_contact", "hands": "hand_hand_volume_cm3"}
SUMMED = ("penetration", "fingers")   # a two-hand pair's score is its hands' sum; the rest are the pair's
MAX_UNDO = 100
MAX_LOG = 200
SETTINGS_FILE = "app.json"


def config_dir() -> Path:
    """Where the app remembers its settings: ``$CGEN_TOOL_CONFIG``, else the XDG config folder."""
    if os.environ.get("CGEN_TOOL_CONFIG"):
        return Path(os.environ["CGEN_TOOL_CONFIG"])
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "cgen-tool"


@dataclass
class Settings:
    """What the app remembers between runs (``app.json`` in :func:`config_dir`)."""

    recent: list[str] = field(default_factory=list)
    samples: int = 8
    side: str = "right"
    seed: int = 0
    preset: str = "balanced"
    candidates: float = 3.0
    lock: str | None = None
    model: str | None = None
    export_preset: str = "blender"
    stage_format: str = "usda"
    mesh_format: str = "obj"
    previews: bool = True
    out: str = "out/app"
    region_radius_cm: float = 2.0

    @classmethod
    def load(cls, path: Path) -> "Settings":
        """The saved settings; defaults for anything missing, unreadable or of the wrong type."""
        try:
            saved = json.loads(path.read_text())
        except (OSError, ValueError):
            return cls()
        defaults = cls()
        values = {}
        for spec in dataclasses.fields(cls):
            value = saved.get(spec.name) if isinstance(saved, dict) else None
            default = getattr(defaults, spec.name)
            if value is not None and (default is None or isinstance(value, type(default))
                                      or (isinstance(default, float) and isinstance(value, int))):
                values[spec.name] = value
        if values.get("side") == "both":   # the old name of either
            values["side"] = "either"
        return cls(**values)

    def save(self, path: Path) -> None:
        from cgen_tool.core.atomic import atomic_write

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "w") as handle:
            json.dump(dataclasses.asdict(self), handle, indent=1)


@dataclass(frozen=True)
class Sample:
    """One result in the Samples list: its grasp (a two-hand pair's right hand, with its left
    hand as ``partner``), the artist's mark, whether it was edited."""

    grasp: Grasp
    mark: str = ""          # "", "keep" or "discard"
    edited: bool = False
    partner: Grasp | None = None

    @property
    def grasps(self) -> tuple[Grasp, ...]:
        """The sample's hands: one, or a pair's right and left."""
        return (self.grasp,) if self.partner is None else (self.grasp, self.partner)

    def score(self, key: str) -> float:
        name = SCORE_KEYS.get(key, key)
        if key in SUMMED:
            return float(sum(g.scores.get(name, math.nan) for g in self.grasps))
        return float(self.grasp.scores.get(name, math.nan))

    def replaced(self, side: str, grasp: Grasp) -> "Sample":
        """This sample, edited: its hand of ``side`` (a pair's right or left) now ``grasp``,
        numbered as the hand it replaces (a pair's hands share their sample number)."""
        if self.partner is None:
            return Sample(grasp, self.mark, True)
        if side == "left":
            return Sample(self.grasp, self.mark, True, dataclasses.replace(grasp, sample=self.partner.sample))
        return Sample(dataclasses.replace(grasp, sample=self.grasp.sample), self.mark, True, self.partner)


def samples_of(grasps: list[Grasp]) -> list[Sample]:
    """The Samples list of generated grasps: a two-hand pair is one sample."""
    from cgen_tool.core.types import sample_groups

    return [Sample(grasps[group[0]], partner=grasps[group[1]] if len(group) == 2 else None)
            for group in sample_groups(grasps)]


@dataclass(frozen=True)
class Snapshot:
    """What undo and redo restore: the samples, the selection, the region and the sequence."""

    samples: tuple[Sample, ...]
    selected: int | None
    region: tuple[tuple[float, float, float], ...]
    sequence: Any = None
    sequence_path: Path | None = None


@dataclass
class View:
    """Viewport toggles (not undone: they change nothing that is exported)."""

    heat_map: bool = False
    part_colours: bool = False
    object_opacity: float = 1.0
    wireframe: bool = False
    time: float = 1.0          # 0: the open hand at the start of the approach; 1: the grasp
    sequence: bool = False     # show the loaded two-hand sequence instead of the selected sample


class AppModel:
    """The app's state and every action of its panels."""

    def __init__(self, config: Path | None = None, work_dir: Path | None = None,
                 operators: dict[str, Operator] | None = None) -> None:
        self.settings_path = (config or config_dir()) / SETTINGS_FILE
        self.settings = Settings.load(self.settings_path)
        self._own_work_dir = work_dir is None   # a folder of our own is removed on close
        self.work_dir = Path(work_dir or tempfile.mkdtemp(prefix="cgen-tool-app-"))
        self.operators = operators or registry()
        self.worker = OperatorWorker()
        self.object_path: Path | None = None
        self.object: ObjectMesh | None = None
        self.object_line = ""
        self.units: str | None = None
        self.up: str | None = None
        self.samples: list[Sample] = []
        self.provenance: dict[str, Any] = {}   # how the samples were generated, as generate recorded it
        self.selected: int | None = None
        self.edit_side = "right"          # which hand of a two-hand pair the Edit panel moves
        self.region: list[tuple[float, float, float]] = []   # picked points, scene frame, metres
        self.view = View()
        self.log: list[str] = []          # the status lines so far, the latest last
        self.sequence: Any = None        # a TwoHandSequence when one is loaded
        self.sequence_path: Path | None = None
        self.frame = 0
        self.message = ""
        self.written: list[Path] = []
        self.revision = 0                # bumped on every change the window must show
        self._undo: list[Snapshot] = []
        self._redo: list[Snapshot] = []
        self._on_done: Callable[[Any], None] | None = None
        self._hands: Callable[[str], Any] | None = None

    def hand(self, side: str) -> Any:
        """The built-in hand of ``side`` (a :class:`~cgen_tool.hand.model.HandModel`), built once."""
        if self._hands is None:
            from cgen_tool.hand.model import HandModel, hands_by_side

            self._hands = hands_by_side(HandModel.builtin("right"))
        return self._hands(side)

    # -- messages -----------------------------------------------------------------------
    def _say(self, line: str) -> None:
        self.message = line
        self.log = (self.log + [line])[-MAX_LOG:]
        self.revision += 1

    def _guarded(self, action: Callable[[], Any]) -> Any:
        """Run an action; a failure becomes the message line, never an exception."""
        try:
            return action()
        except Exception as exc:
            self._say(error_line(exc))
            return None

    def _ctx(self) -> Context:
        return Context(log=self._say, warn=lambda text: self._say(f"warning: {text}"))

    # -- undo -----------------------------------------------------------------------------
    def _snapshot(self) -> Snapshot:
        return Snapshot(tuple(self.samples), self.selected, tuple(self.region), self.sequence, self.sequence_path)

    def _restore(self, snap: Snapshot) -> None:
        self.samples, self.selected, self.region = list(snap.samples), snap.selected, list(snap.region)
        self.sequence, self.sequence_path = snap.sequence, snap.sequence_path
        if self.sequence is not None:
            self.frame = min(self.frame, self.sequence.frames - 1)
        self.revision += 1

    def _changing(self) -> None:
        """Call before every undoable change."""
        self._undo = (self._undo + [self._snapshot()])[-MAX_UNDO:]
        self._redo.clear()

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo(self) -> None:
        if self._undo:
            self._redo.append(self._snapshot())
            self._restore(self._undo.pop())

    def redo(self) -> None:
        if self._redo:
            self._undo.append(self._snapshot())
            self._restore(self._redo.pop())

    # -- asset ----------------------------------------------------------------------------
    def open_object(self, path: str | os.PathLike, units: str | None = None, up: str | None = None) -> bool:
        """Read an asset (the ``inspect`` operator); the samples and the undo history start afresh."""
        def action() -> bool:
            loaded = self.operators["inspect"](ctx=self._ctx(), object=Path(path), units=units, up=up)
            self.object_path, self.object, self.units, self.up = Path(path), loaded.mesh, units, up
            from cgen_tool.app.operators.edit import describe_object

            self.object_line = describe_object(loaded)
            self.samples, self.selected, self.region = [], None, []
            self._undo.clear()
            self._redo.clear()
            recent = [str(Path(path).resolve())] + [p for p in self.settings.recent if p != str(Path(path).resolve())]
            self.settings.recent = recent[:8]
            self.revision += 1
            return True
        return bool(self._guarded(action))

    def open_demo(self, name: str = DEMO_OBJECTS[0]) -> bool:
        """A bundled object of the library, written to the work folder as OBJ and opened."""
        def action() -> Path:
            from exporters.mesh import write_mesh

            from cgen_tool.objects.library import build_object, library

            specs = {s.name: s for s in library("val")}
            if name not in specs:
                raise CgenError(f"{name}: not a bundled object (try {', '.join(DEMO_OBJECTS)})")
            mesh = build_object(specs[name])
            path = self.work_dir / "objects" / f"{name.split('/')[-1]}.obj"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_mesh(path, mesh.vertices, mesh.faces)
            return path
        path = self._guarded(action)
        return path is not None and self.open_object(path, units="m", up="y")

    # -- background jobs ------------------------------------------------------------------
    @property
    def busy(self) -> bool:
        return self.worker.busy

    def _run(self, name: str, params: Any, on_done: Callable[[Any], None]) -> bool:
        if self.busy:
            self._say(f"error: {self.worker.job.name} is still running; wait for it or cancel it")
            return False
        self.message = f"{name}..."
        self._on_done = on_done
        self.worker.start(name, params)
        self.revision += 1
        return True

    def poll(self) -> bool:
        """Take in what the worker did since the last call (the window calls this every
        tick); whether a job ended."""
        job = self.worker.job
        outcome = self.worker.poll()
        if job is not None:
            for line in job.lines:
                self._say(line)
            job.lines.clear()
        if outcome is None:
            return False
        kind, value = outcome
        done, self._on_done = self._on_done, None
        if kind == "error":
            self._say(value)
        elif done is not None:
            self._guarded(lambda: done(value))
        self.revision += 1
        return True

    def wait(self, timeout_s: float = 600.0) -> bool:
        """Block until the running job ends (scripts and tests); whether it did."""
        import time

        end = time.monotonic() + timeout_s
        while self.busy and time.monotonic() < end:
            if self.poll():
                return True
            time.sleep(0.02)
        return not self.busy

    def cancel(self) -> None:
        if self.busy:
            name = self.worker.job.name
            self.worker.cancel()
            self._on_done = None
            self._say(f"{name} cancelled")

    @property
    def progress(self) -> tuple[float, str]:
        job = self.worker.job
        return (job.fraction, job.text) if job is not None else (0.0, "")

    def close(self) -> None:
        """Stop the worker, save the settings, and remove the work folder if it is ours."""
        self.worker.close()
        self._guarded(lambda: self.settings.save(self.settings_path))
        if self._own_work_dir:
            import shutil

            shutil.rmtree(self.work_dir, ignore_errors=True)

    # -- generate -------------------------------------------------------------------------
    def region_text(self) -> str | None:
        """The picked or painted region as the generate operator's ``--region``, in the asset's
        own units and axes: ``ball:X,Y,Z,R`` for one point, ``balls:...;...`` for a stroke,
        each point with the brush's radius."""
        if not self.region or self.object is None:
            return None
        from cgen_tool.objects.loading import UP_AXES

        turn, scale = UP_AXES[self.object.up_axis], self.object.scale_to_metres
        radius = self.settings.region_radius_cm / 100.0 / scale
        local = np.asarray(self.region) @ turn / scale          # turn.T @ p per row: back to the file's axes
        balls = ";".join(",".join(f"{v:.6g}" for v in (*point, radius)) for point in local)
        return f"{'balls' if len(self.region) > 1 else 'ball'}:{balls}"

    def generate_params(self) -> Any:
        from cgen_tool.app.operators.generate import GenerateParams

        s = self.settings
        return GenerateParams(object=self.object_path, out=self.work_dir / "generated", samples=s.samples,
                              side=s.side, seed=s.seed, preset=s.preset, candidates=s.candidates, lock=s.lock,
                              model=Path(s.model) if s.model else None, region=self.region_text(),
                              units=self.units, up=self.up, previews=False)

    def generate(self) -> bool:
        """Generate the Generate panel's samples (the ``generate`` operator, in the worker)."""
        if self.object_path is None:
            self._say("error: open an object first (Asset panel)")
            return False

        def done(result: Any) -> None:
            from exporters.params import read_extra

            self._changing()
            self.provenance = read_extra(result.folder / "grasps.json").get("provenance", {})
            self.samples = samples_of(result.grasps)
            self.selected = 0 if self.samples else None
            pairs = sum(s.partner is not None for s in self.samples)
            self._say(f"{len(self.samples)} {'two-hand ' if pairs == len(self.samples) else ''}samples on "
                      f"{self.object.name}")
        return self._run("generate", self.generate_params(), done)

    # -- samples --------------------------------------------------------------------------
    def select(self, index: int | None) -> None:
        if index is None or 0 <= index < len(self.samples):
            self.selected = index
            self.view.sequence = False
            self.revision += 1

    def step(self, offset: int) -> None:
        """Next (+1) or previous (-1) sample, wrapping around."""
        if self.samples:
            self.select(((self.selected if self.selected is not None else -offset) + offset) % len(self.samples))

    def mark(self, mark: str, index: int | None = None) -> None:
        """Keep or discard a sample (the selected one by default); the same mark again clears it."""
        index = self.selected if index is None else index
        if index is None or not 0 <= index < len(self.samples):
            return
        self._changing()
        sample = self.samples[index]
        self.samples[index] = dataclasses.replace(sample, mark="" if sample.mark == mark else mark)
        self.revision += 1

    def order(self, key: str = "", descending: bool = False) -> list[int]:
        """Sample indices sorted by a score (``hold``, ``penetration``, ``fingers``); NaNs last."""
        indices = list(range(len(self.samples)))
        if not key:
            return indices
        values = [self.samples[k].score(key) for k in indices]
        return sorted(indices, key=lambda k: (math.isnan(values[k]), -values[k] if descending else values[k]))

    def kept(self) -> list[int]:
        """The samples to export: those marked keep, else every one not discarded."""
        keep = [k for k, s in enumerate(self.samples) if s.mark == "keep"]
        return keep or [k for k, s in enumerate(self.samples) if s.mark != "discard"]

    # -- region ---------------------------------------------------------------------------
    def add_region_point(self, point: Any, stroke: bool = False) -> None:
        """Pick a "grasp here" point (scene metres). ``stroke``: part of the paint stroke the
        previous point began, undone with it in one step."""
        if not stroke:
            self._changing()
        self.region.append(tuple(float(v) for v in np.asarray(point, float)[:3]))
        self.revision += 1

    def clear_region(self) -> None:
        if self.region:
            self._changing()
            self.region = []
            self.revision += 1

    def holding_region(self) -> list[int]:
        """The samples that hold the object by the picked region (thumb and two fingers in
        it); every sample when there is no region."""
        text = self.region_text()
        if text is None:
            return list(range(len(self.samples)))
        from cgen_tool.generation.region import region_in_scene
        from cgen_tool.generation.selection import holds_region

        region = region_in_scene(text, self.object)
        return [k for k, s in enumerate(self.samples)
                if any(holds_region(self.object, g, self.hand(g.side), region) for g in s.grasps)]

    # -- edit -----------------------------------------------------------------------------
    def _edit(self, change: Callable[[Grasp], Grasp]) -> None:
        if self.selected is None:
            self._say("error: select a sample to edit")
            return
        self._changing()
        sample = self.samples[self.selected]
        self.samples[self.selected] = sample.replaced(self.edit_side, change(self.edited_grasp()))
        self.revision += 1

    def edited_grasp(self) -> Grasp | None:
        """The hand the Edit panel acts on: the selected sample's, a pair's right or left one by
        :attr:`edit_side`."""
        if self.selected is None:
            return None
        sample = self.samples[self.selected]
        return sample.partner if sample.partner is not None and self.edit_side == "left" else sample.grasp

    def nudge(self, offset_m: Any) -> None:
        """Move the selected hand by ``offset_m`` (scene axes, metres)."""
        self._edit(lambda g: dataclasses.replace(g, trans=g.trans + np.asarray(offset_m, float)))

    def turn(self, axis: Any, degrees: float) -> None:
        """Turn the selected hand about its wrist by ``degrees`` about the scene ``axis``."""
        def change(g: Grasp) -> Grasp:
            from scipy.spatial.transform import Rotation

            hand = self.hand(g.side)
            wrist = hand.skin_grasp(g).joint_positions[0, 0].numpy().astype(float)
            turn = Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float) / np.linalg.norm(axis))
            pose = g.pose.copy()
            pose[:3] = (turn * Rotation.from_rotvec(g.pose[:3])).as_rotvec()
            # the skin turns about the rest wrist J0: keep the posed wrist where it was
            moved = dataclasses.replace(g, pose=pose)
            shift = wrist - hand.skin_grasp(moved).joint_positions[0, 0].numpy().astype(float)
            return dataclasses.replace(moved, trans=g.trans + shift)
        self._edit(change)

    def bend(self, finger: str, curl_rad: float = 0.0, spread_rad: float = 0.0) -> None:
        """Curl (flexion, every joint of the finger) or spread (abduction at its base) one
        finger of the selected hand, kept inside the joint limits."""
        import torch

        if finger not in FINGER_JOINTS:
            self._say(f"error: {finger}: not a finger ({', '.join(FINGERS)})")
            return

        def change(g: Grasp) -> Grasp:
            hand = self.hand(g.side)
            pose = torch.as_tensor(g.pose, dtype=hand.dtype)[None]
            angles = hand.angles(pose)
            rows = list(FINGER_JOINTS[finger])
            angles[0, rows, 0] += curl_rad
            angles[0, rows[0], 1] += spread_rad
            angles = hand.limits.clamp(angles)
            new = hand.pose_from_angles(pose[:, :3], angles)[0].numpy().astype(np.float64)
            return dataclasses.replace(g, pose=new)
        self._edit(change)

    def _session_file(self, grasps: list[Grasp], name: str) -> Path:
        from exporters.params import write_params

        extra = {"object": self.object.name, "up": self.object.up_axis, "provenance": self.provenance}
        return write_params(self.work_dir / name, grasps, extra=extra, with_maps=True)

    def resolve(self) -> bool:
        """Solve the selected (edited) sample again from where it is (the ``refine`` operator)."""
        if self.selected is None:
            self._say("error: select a sample to re-solve")
            return False
        from cgen_tool.app.operators.edit import RefineParams

        index, side = self.selected, self.edit_side
        path = self._session_file([self.edited_grasp()], "edit.json")
        params = RefineParams(grasps=path, object=self.object_path, units=self.units, up=self.up, sample=0,
                              preset=self.settings.preset, out=self.work_dir / "refined.json")

        def done(result: Any) -> None:
            self._changing()
            self.samples[index] = self.samples[index].replaced(side, result.grasps[0])
            self._say(f"sample {index} re-solved" + (f" ({side} hand)" if self.samples[index].partner else ""))
        return self._run("refine", params, done)

    # -- export ---------------------------------------------------------------------------
    def export_params(self, out: Path | None = None) -> Any:
        from cgen_tool.app.operators.edit import ExportGraspsParams

        s = self.settings
        path = self._session_file([g for sample in self.samples for g in sample.grasps], "session.json")
        chosen = self.kept()
        samples = None if chosen == list(range(len(self.samples))) else ",".join(map(str, chosen))
        return ExportGraspsParams(grasps=path, object=self.object_path, units=self.units, up=self.up,
                                  samples=samples, out=Path(out or s.out), export_preset=s.export_preset,
                                  stage_format=s.stage_format, mesh_format=s.mesh_format, previews=s.previews)

    def export(self, out: Path | None = None) -> bool:
        """Write the kept samples as a results folder (the ``export`` operator)."""
        if not self.samples:
            self._say("error: nothing to export: generate samples first")
            return False
        params = self._guarded(lambda: self.export_params(out))
        if params is None:
            return False

        def done(result: Any) -> None:
            self.written = sorted(result.folder.iterdir())
            self._say(f"wrote {len(result.grasps)} grasps to {result.folder} "
                      f"({', '.join(p.name for p in self.written)})")
        return self._run("export", params, done)

    # -- sequence -------------------------------------------------------------------------
    def open_sequence(self, path: str | os.PathLike) -> bool:
        def action() -> bool:
            from cgen_tool.core.sequence import read_sequence

            self.sequence, self.sequence_path, self.frame = read_sequence(Path(path)), Path(path), 0
            self.view.sequence = True
            self._say(f"{Path(path).name}: {self.sequence.frames} frames at {self.sequence.fps:g} fps, "
                      f"hands: {', '.join(self.sequence.tracks)}")
            return True
        return bool(self._guarded(action))

    def set_frame(self, frame: int) -> None:
        if self.sequence is not None:
            self.frame = int(np.clip(frame, 0, self.sequence.frames - 1))
            self.view.sequence = True
            self.revision += 1

    def clean_up_sequence(self) -> bool:
        """Move the sequence's hands out of each other, keeping their contacts (the ``sequence``
        operator's clean-up). The cleaned sequence, written to the work folder, replaces the
        loaded one; undo brings the loaded one back."""
        if self.sequence_path is None:
            self._say("error: open a sequence first (Sequence panel)")
            return False
        from cgen_tool.app.operators.sequence import SequenceParams

        out = self.work_dir / "sequences" / f"{self.sequence_path.stem}_clean.npz"
        out.parent.mkdir(parents=True, exist_ok=True)

        def done(written: Any) -> None:
            from cgen_tool.core.sequence import read_sequence

            cleaned = read_sequence(out)
            self._changing()
            self.sequence, self.sequence_path = cleaned, out
            self.view.sequence = True
            summary = next((line for line in reversed(self.log) if line.startswith("clean-up")), None)
            if summary is not None:
                self._say(summary)
        return self._run("sequence", SequenceParams(sequence=self.sequence_path, clean_up=True, out=out), done)

    def generate_other_hand(self) -> bool:
        """Generate the Generate panel's side of hand on the other hand of the sequence's current
        frame (the ``hand-on-hand`` operator): that posed hand becomes the object, and the
        samples the list, as after Generate."""
        if self.sequence_path is None:
            self._say("error: open a sequence first (Sequence panel)")
            return False
        from cgen_tool.app.operators.hand_on_hand import HandOnHandParams

        s = self.settings
        side = s.side if s.side in ("right", "left") else "left"
        params = HandOnHandParams(sequence=self.sequence_path, frame=self.frame, side=side,
                                  out=self.work_dir / "hand_on_hand", samples=s.samples, seed=s.seed, preset=s.preset,
                                  candidates=s.candidates, model=Path(s.model) if s.model else None, previews=False)

        def done(result: Any) -> None:
            from exporters.params import read_extra

            if not self.open_object(result.folder / "object.obj", units="m", up="y"):
                return
            self.provenance = read_extra(result.folder / "grasps.json").get("provenance", {})
            self.samples = samples_of(result.grasps)
            self.selected = 0 if self.samples else None
            self.view.sequence = False
            self._say(f"{len(self.samples)} {side} hands on {result.folder.name}")
        return self._run("hand-on-hand", params, done)

    def export_sequence(self, stage: Path) -> bool:
        """The loaded sequence as a USD stage (the ``sequence`` operator)."""
        if self.sequence_path is None:
            self._say("error: open a sequence first (Sequence panel)")
            return False
        from cgen_tool.app.operators.sequence import SequenceParams

        params = SequenceParams(sequence=self.sequence_path, stage=Path(stage),
                                export_preset=self.settings.export_preset)
        return self._run("sequence", params, lambda written: self._say(f"wrote {', '.join(map(str, written))}"))
