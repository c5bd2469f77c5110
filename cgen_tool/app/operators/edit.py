"""``inspect``, ``refine`` and ``export``: an asset read, a grasp re-solved, grasps written.

These are the desktop app's Asset, Edit and Export actions, and commands of their own:
``generate`` writes a results folder, ``refine`` solves an edited grasp of its grasp file
again, and ``export`` writes a results folder from a grasp file (a subset, or edited grasps),
through the same exporters ``generate`` uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cgen_tool.app.operators.generate import UNITS, UP_AXES, ExportParams, wait_param
from cgen_tool.app.registry import Context, operator, param, seed_param
from cgen_tool.core.presets import preset_names

if TYPE_CHECKING:
    from cgen_tool.core.types import Grasp
    from cgen_tool.objects.loading import LoadedObject


@dataclass(kw_only=True)
class InspectParams:
    object: Path = param(help="The object: OBJ, PLY, STL, OFF, GLB/GLTF or USD.", argument=True)
    units: str | None = param(None, "Units of the asset (default: detect).", choices=UNITS)
    up: str | None = param(None, "The asset's up axis [default: a USD stage's upAxis, else y].", choices=UP_AXES)


def describe_object(loaded: LoadedObject) -> str:
    """One line on an asset as it was read: size in the scene frame, units, up axis, mesh."""
    mesh = loaded.mesh
    size_cm = (mesh.vertices.max(0) - mesh.vertices.min(0)) * 100.0
    units = f"{loaded.units}{', detected from its size' if loaded.detected else ''}"
    return (f"{mesh.name}: {size_cm[0]:.1f} x {size_cm[1]:.1f} x {size_cm[2]:.1f} cm (units {units}; up "
            f"+{mesh.up_axis.lstrip('-').upper()}{' flipped' if mesh.up_axis.startswith('-') else ''}), "
            f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces")


@operator("inspect", InspectParams)
def inspect(params: InspectParams, ctx: Context) -> LoadedObject:
    """Read an object as generate would and say what was found: its size, the units and up
    axis assumed, what was repaired."""
    from cgen_tool.objects.loading import load_object

    loaded = load_object(params.object, units=params.units, up=params.up)
    ctx.log(describe_object(loaded))
    if loaded.note:
        ctx.warn(f"{params.object}: {loaded.note}")
    return loaded


@dataclass(kw_only=True)
class GraspFileParams:
    """A grasp file and the object its grasps hold."""

    grasps: Path = param(help="A grasp file (grasps.json of a results folder, or the folder).", argument=True)
    object: Path | None = param(None, "The object the grasps hold [default: the results folder's object.obj].")
    units: str | None = param(None, "Units of --object [default: those it was generated with, else detect].",
                              choices=UNITS)
    up: str | None = param(None, "Up axis of --object [default: that it was generated with, else y].",
                           choices=UP_AXES)

    def grasp_file(self) -> Path:
        from cgen_tool.results.folder import GRASPS_FILE

        return self.grasps / GRASPS_FILE if self.grasps.is_dir() else self.grasps

    def read(self) -> tuple[list[Grasp], dict[str, Any], LoadedObject]:
        """The grasps, the file's extra metadata, and the object loaded as they were made on it."""
        from exporters.params import read_extra, read_params

        from cgen_tool.core.errors import CgenError
        from cgen_tool.objects.loading import load_object
        from cgen_tool.results.folder import OBJECT_FILE

        path = self.grasp_file()
        grasps, extra = read_params(path), read_extra(path)
        settings = extra.get("provenance", {}).get("settings", {})
        if self.object is not None:
            loaded = load_object(self.object, units=self.units or settings.get("units"),
                                 up=self.up or settings.get("up") or extra.get("up"))
        else:
            stored = path.parent / OBJECT_FILE
            if not stored.is_file():
                raise CgenError(f"{path}: no {OBJECT_FILE} beside it; name the object with --object")
            loaded = load_object(stored, units="m")   # the results folder's copy: metres, already Y-up
            loaded.mesh.name = str(extra.get("object") or loaded.mesh.name)
            loaded.mesh.up_axis = str(extra.get("up") or "y")
        return grasps, extra, loaded


def sample_list(text: str | None, count: int) -> list[int]:
    """``"0,2,5-7"`` as sample indices below ``count``, in the order given; all when None."""
    from cgen_tool.core.errors import CgenError

    if text is None:
        return list(range(count))
    chosen: list[int] = []
    for item in text.split(","):
        first, dash, last = item.strip().partition("-")
        try:
            span = range(int(first), int(last) + 1) if dash else [int(first)]
        except ValueError:
            raise CgenError(f"--samples {text!r}: write sample numbers and ranges, e.g. 0,2,5-7") from None
        for k in span:
            if not 0 <= k < count:
                raise CgenError(f"--samples {text!r}: sample {k} does not exist (the file holds 0 to {count - 1})")
            if k not in chosen:
                chosen.append(k)
    if not chosen:
        raise CgenError(f"--samples {text!r}: names no sample")
    return chosen


@dataclass(kw_only=True)
class RefineParams(GraspFileParams):
    sample: int = param(0, "The grasp to solve again.", minimum=0)
    preset: str = param("balanced", "Solver quality.", choices=lambda: preset_names("solver"))
    seed: int = seed_param("Seed of the object's surface samples.")
    out: Path = param(help="Write the grasp file here, the sample replaced by its refined grasp.")


@dataclass
class RefineResult:
    path: Path
    grasps: list[Any]    # every grasp of the file, the refined one at its place
    sample: int


@operator("refine", RefineParams)
def refine(params: RefineParams, ctx: Context) -> RefineResult:
    """Solve one grasp of a grasp file again from its own pose, after an edit (a hand moved, a
    finger bent): the fingers settle onto the surface the hand is near and out of the object.
    Writes the file with that grasp replaced and its scores measured again."""
    from exporters.params import write_params

    from cgen_tool.contact.solver import ContactSolver
    from cgen_tool.core.errors import CgenError
    from cgen_tool.generation.pipeline import refine_grasps
    from cgen_tool.hand.model import HandModel

    grasps, extra, loaded = params.read()
    if params.sample >= len(grasps):
        raise CgenError(f"--sample {params.sample}: {params.grasp_file()} holds samples 0 to {len(grasps) - 1}")
    solver = ContactSolver(HandModel.builtin("right"))   # the solver alone: re-solving samples no maps
    ctx.cancel.raise_if_cancelled()
    refined = refine_grasps(loaded.mesh, [grasps[params.sample]], solver, params.preset, params.seed)[0]
    grasps = grasps[:params.sample] + [refined] + grasps[params.sample + 1:]
    path = write_params(params.out, grasps, extra=extra, with_maps=True)
    scores = refined.scores
    ctx.log(f"sample {params.sample} refined: drop test {scores['sim_displacement_cm']:.2f} cm, penetration "
            f"{scores['penetration_volume_cm3']:.2f} cm3, {int(scores['fingers_in_contact'])} fingers in contact; "
            f"wrote {path}")
    return RefineResult(path, grasps, params.sample)


@dataclass(kw_only=True)
class ExportGraspsParams(ExportParams, GraspFileParams):
    samples: str | None = param(None, "Export these samples, e.g. 0,2,5-7 [default: all].", flags=("-n", "--samples"))
    out: Path = param(Path("out/export"), "Output folder; results go to OUT/<object name>/.")
    wait: bool = wait_param()


@dataclass
class ExportResult:
    folder: Path
    grasps: list[Any]


@operator("export", ExportGraspsParams)
def export(params: ExportGraspsParams, ctx: Context) -> ExportResult:
    """Write a results folder (USD stage, meshes, parameters, previews) from a grasp file: all
    its grasps or those of --samples, as generate would have written them."""
    from cgen_tool.core.atomic import check_writable_dir, ensure_writable_dir
    from cgen_tool.core.lock import output_lock
    from cgen_tool.core.types import sample_groups
    from cgen_tool.hand.model import HandModel, hands_by_side
    from cgen_tool.results.folder import check_options, check_output_name, check_replaceable, write_object_results

    grasps, extra, loaded = params.read()
    options = params.export_options(extra.get("provenance", {}))
    check_options(options)
    groups = sample_groups(grasps)               # a two-hand pair is one sample
    chosen = [grasps[i] for k in sample_list(params.samples, len(groups)) for i in groups[k]]
    name = check_output_name(loaded.mesh.name, str(params.object or params.grasp_file()))
    check_writable_dir(params.out)
    out = ensure_writable_dir(params.out)
    hand_for = hands_by_side(HandModel.builtin("right"))
    with output_lock(out / name, inside=False, wait=params.wait, on_wait=ctx.warn):
        check_replaceable(out / name)
        folder = write_object_results(out, name, loaded.mesh, chosen, hand_for, options)
    ctx.log(f"wrote {len(chosen)} grasps to {folder}")
    return ExportResult(folder, chosen)
