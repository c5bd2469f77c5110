"""``generate`` (one object) and ``batch`` (a folder of objects): grasps to results folders."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cgen_tool.app.registry import Context, ExecutorParams, operator, param, seed_param
from cgen_tool.core.presets import preset_names

if TYPE_CHECKING:
    from cgen_tool.app.batch import BatchSummary
    from cgen_tool.core.types import ObjectMesh
    from cgen_tool.generation.pipeline import GenerateRequest
    from cgen_tool.results.folder import ExportOptions


def _exporter_names() -> list[str]:
    from exporters.plugins import exporter_names

    return exporter_names()


def _naming_names() -> list[str]:
    from exporters.rig import naming_names

    return naming_names()


UNITS = ("m", "cm", "mm", "in")          # what --units takes (objects.loading's unit names)
UP_AXES = ("y", "z", "-y", "-z")         # what --up takes (objects.loading.UP_AXES)


def wait_param() -> Any:
    """A ``--wait`` switch for operators that lock their output."""
    return param(False, "When another run is writing the same output, wait for it to finish instead of "
                        "failing at once.", is_flag=True)


@dataclass(kw_only=True)
class ExportParams:
    """The files written besides the grasp parameters: what ``generate``, ``batch`` and
    ``export`` share."""

    export_preset: str = param("blender", lambda: f"USD target ({', '.join(preset_names('export'))}).")
    stage_format: str = param("usda", "USD stage file format.", choices=("usda", "usdc"))
    mesh_format: str = param("obj", "Posed hand mesh format.", choices=("obj", "ply", "glb"))
    previews: bool = param(True, "Render preview sheets.")
    turntable: bool = param(False, "Also render a turntable GIF per object.", is_flag=True)
    exporter: tuple[str, ...] = param((), lambda: "Also run this installed exporter (repeat for more; installed: "
                                      f"{', '.join(_exporter_names()) or 'none'}).", multiple=True)
    fps: float | None = param(None, "Frame rate of the stage's approach-and-hold animation [default: the export "
                                    "preset's, 24].", minimum=1.0, maximum=1000.0)
    approach_frames: int | None = param(None, "Frames from the open hand to the grasp [default: the export preset's, "
                                              "24].", minimum=1, maximum=10_000)
    hold_frames: int | None = param(None, "Frames the grasp is held after it closes [default: the export preset's, "
                                          "12].", minimum=0, maximum=10_000)
    lift_frames: int | None = param(None, "After the grasp, lift the object 10 cm with the hand over this many "
                                          "frames (the object follows the hand) [default: the export preset's, 0: no "
                                          "lift].", minimum=0, maximum=10_000)
    joint_names: str | None = param(None, lambda: "Joint naming convention of the rigs "
                                    f"({', '.join(_naming_names())}) [default: the export preset's, cgen].",
                                    choices=lambda: _naming_names())
    sample_stages: bool = param(False, "Also write shot.usda and samples/sample_NNN.usda: small stages that each "
                                       "show one sample, for DCCs that cannot switch variants (Blender).",
                                is_flag=True)
    gltf: bool = param(False, "Also write sample_NNN.glb: the object and the rigged, animated hand of each sample "
                              "(glTF 2.0, for game engines and web viewers).", is_flag=True)

    def export_options(self, provenance: dict[str, Any] | None = None) -> ExportOptions:
        """The results folder's options; ``provenance`` is recorded in grasps.json and the stage."""
        from cgen_tool.results.folder import ExportOptions

        return ExportOptions(export_preset=self.export_preset, stage_format=self.stage_format,
                             mesh_format=self.mesh_format, previews=self.previews, turntable=self.turntable,
                             exporters=tuple(self.exporter), fps=self.fps, approach_frames=self.approach_frames,
                             hold_frames=self.hold_frames, lift_frames=self.lift_frames,
                             joint_names=self.joint_names, sample_stages=self.sample_stages,
                             animated_glb=self.gltf, provenance=provenance or {})


@dataclass(kw_only=True)
class RequestParams:
    """What to generate: the request of ``generate``, ``batch`` and the desktop app."""

    samples: int = param(20, "Grasps per object.", flags=("-n", "--samples"), minimum=1, maximum=1000)
    side: str = param("right", "Which hand: right, left, either (one-hand samples, right and left alternating; "
                               "'both' is its old name), or two (a right and a left hand holding the object "
                               "together; the shipped two-hand model unless --model says otherwise).", choices=("right", "left", "either", "two", "both"))
    seed: int = seed_param("Seed of the samples.")
    lock: str | None = param(None, "Keep the first sample's contact (and part) code and vary the rest.",
                             choices=("contact", "contact+part"))
    preset: str = param("balanced", "Solver quality.", choices=lambda: preset_names("solver"))
    candidates: float = param(3.0, "Solve this many times the samples and keep the grasps that hold the object "
                                   "best in a quick hold test along all six axis directions; while too few "
                                   "hold along down, solve as many again, up to three rounds (1: keep every "
                                   "solved sample).", minimum=1.0,
                              maximum=20.0)
    model: Path | None = param(None, "A trained model file [default: the shipped model].")
    region: str | None = param(None, "Grasp here: keep only grasps whose thumb and two fingers touch the object "
                                     "inside ball:X,Y,Z,R, balls:X,Y,Z,R;X,Y,Z,R;... (a painted area) or "
                                     "box:X0,Y0,Z0,X1,Y1,Z1 (the asset's own units and axes), e.g. a pan by its "
                                     "handle.")
    units: str | None = param(None, "Units of the assets (default: detect).", choices=UNITS)
    up: str | None = param(None, "The assets' up axis, stood up as the scene's +Y so that grasps hold against the "
                                 "object's own down [default: a USD stage's upAxis, else y].",
                           choices=UP_AXES)
    hold_test: bool = param(False, "Also drop the object into each kept sample's static hands for 1 s with "
                                   "gravity along each of +-x, +-y, +-z and record the directions held in "
                                   "grasps.json (hold_directions, held_down; 2-6 s a sample).", is_flag=True)

    def validate(self) -> None:
        if self.side == "both":
            import warnings

            from cgen_tool.core.errors import CgenWarning

            warnings.warn(CgenWarning("--side both is now called --side either (one-hand samples, right and left "
                                      "alternating); 'both' will go"), stacklevel=2)
            self.side = "either"

    def model_path(self) -> Path | None:
        """``--model``, or for ``--side two`` the shipped two-hand model (None: the one-hand one)."""
        if self.model is None and self.side == "two":
            from cgen_tool.generation.pipeline import default_model_path

            return default_model_path("two")
        return self.model

    def request(self) -> GenerateRequest:
        from cgen_tool.generation.pipeline import GenerateRequest

        return GenerateRequest(samples=self.samples, side=self.side, seed=self.seed, lock=self.lock,
                               preset=self.preset, candidates=self.candidates, region=self.region,
                               hold_test=self.hold_test)

    def provenance(self) -> dict[str, Any]:
        """What the outputs record about how they were made (no path of this machine)."""
        from cgen_tool.generation.pipeline import model_record

        return {"model": model_record(self.model_path()), "seed": self.seed,
                "settings": {"samples": self.samples, "side": self.side, "lock": self.lock, "preset": self.preset,
                             "candidates": self.candidates, "units": self.units, "up": self.up,
                             "region": self.region, "hold_test": self.hold_test}}


@dataclass(kw_only=True)
class GenerationParams(ExportParams, RequestParams):
    """What ``generate`` and ``batch`` share: the request and the files to write."""

    wait: bool = wait_param()

    def export_options(self, provenance: dict[str, Any] | None = None) -> ExportOptions:
        return super().export_options(self.provenance() if provenance is None else provenance)


@dataclass(kw_only=True)
class GenerateParams(GenerationParams):
    object: Path = param(help="The object: OBJ, PLY, STL, OFF, GLB/GLTF or USD.", argument=True)
    out: Path = param(Path("out/generate"), "Output folder; results go to OUT/<object name>/.")


@dataclass
class GenerateResult:
    folder: Path
    grasps: list[Any]


@operator("generate", GenerateParams)
def generate(params: GenerateParams, ctx: Context) -> GenerateResult:
    """Generate grasps for one object (OBJ, PLY, STL, OFF, GLB/GLTF or USD) and write a USD
    stage, meshes, parameters and previews under OUT/<object name>/."""
    from cgen_tool.objects.loading import load_object
    from cgen_tool.results.folder import output_name

    check_generation(params, params.out, ctx)
    loaded = load_object(params.object, units=params.units, up=params.up)
    return generate_into(params.out, output_name(params.object), loaded.mesh, loaded.note, params, ctx,
                         what=str(params.object))


def check_generation(params: GenerationParams, out_dir: Path, ctx: Context) -> None:
    """What is refused before anything is read or loaded: the export options, a malformed
    region, an output folder that cannot be written; warns of a scale Blender misreads."""
    from cgen_tool.core.atomic import check_writable_dir
    from cgen_tool.generation.region import parse_region
    from cgen_tool.results.folder import check_options

    options = params.export_options()
    check_options(options)
    _warn_units(options, ctx)
    if params.region is not None:
        parse_region(params.region)
    check_writable_dir(out_dir)


def generate_into(out_dir: Path, name: str, mesh: ObjectMesh, note: str, params: GenerationParams, ctx: Context,
                  what: str) -> GenerateResult:
    """Generate on ``mesh`` and write ``out_dir/name/`` (after :func:`check_generation`): the
    ``generate`` operator once the object is read, shared with ``hand-on-hand`` (whose object
    is a posed hand). ``what`` names the input in warnings."""
    from cgen_tool.core.atomic import ensure_writable_dir
    from cgen_tool.core.lock import output_lock
    from cgen_tool.core.types import sample_groups
    from cgen_tool.generation.pipeline import Generator, check_two_hand_object, generation_steps
    from cgen_tool.results.folder import check_replaceable, write_object_results

    options = params.export_options()
    if params.side == "two":
        check_two_hand_object(mesh)      # refused at the door, before the bar
    generate = Generator.load(params.model_path())
    out = ensure_writable_dir(out_dir)
    with output_lock(out / name, inside=False, wait=params.wait, on_wait=ctx.warn):
        check_replaceable(out / name)
        # notes and the bar once the output is ours: a run refused at the door prints its line alone
        if note:
            ctx.warn(f"{what}: {note}")
        bar = ctx.progress(total=generation_steps(params.request()) + 1, desc="generate", unit="step")

        def step(text: str) -> None:
            ctx.cancel.raise_if_cancelled()
            bar.update(1)
            bar.set_postfix_str(text)

        try:
            grasps = generate(mesh, params.request(), on_step=step)
            step("writing the results folder")
            if len(grasps) < params.samples:
                ctx.warn(f"{what}: {len(grasps)} of {params.samples} samples hold the object by the "
                         "region; raise --candidates for more")
            folder = write_object_results(out, name, mesh, grasps, generate.hand_for, options)
            bar.update(max(0, bar.total - bar.n))
        finally:
            bar.close()
    pairs = len(grasps) - len(sample_groups(grasps))
    ctx.log(f"wrote {len(grasps)} grasps to {folder}"
            + (f" ({pairs} two-hand pair{'s' if pairs > 1 else ''})" if pairs else ""))
    return GenerateResult(folder, grasps)


def _warn_units(options: ExportOptions, ctx: Context) -> None:
    from exporters.animation import blender_scale_warning, resolve_settings

    warning = blender_scale_warning(resolve_settings(options.export_preset), options.export_preset)
    if warning:
        ctx.warn(warning)


@dataclass(kw_only=True)
class BatchParams(GenerationParams, ExecutorParams):
    input_dir: Path = param(help="Folder of object files.", argument=True)
    out: Path = param(help="Results folder.")
    source: Path | None = param(None, "Export grasp parameter files (<name>.json or <name>/grasps.json) "
                                      "instead of generating.")
    workers: int = param(2, "Objects at once, one process each.", minimum=1, maximum=64)


@operator("batch", BatchParams)
def batch(params: BatchParams, ctx: Context) -> BatchSummary:
    """Generate (or export) grasps for every object in INPUT_DIR: a USD stage, meshes,
    parameters and previews per object, and a manifest. Resumes where a previous run stopped;
    objects that fail are recorded in the manifest (exit status 3) while the rest go on."""
    from cgen_tool.app.batch import GenerateSource, ParamsSource, run_batch
    from cgen_tool.generation.pipeline import load_generator

    from cgen_tool.generation.region import parse_region

    _warn_units(params.export_options(), ctx)
    if params.region is not None:
        parse_region(params.region)   # once, not once per object
    if params.source is not None:
        source = ParamsSource(params.source)
    else:
        load_generator(params.model_path())  # fail now, not once per object, when there is no model
        source = GenerateSource(params.request(), params.model_path())
    summary = run_batch(params.input_dir, params.out, source, params.export_options(), params.workers, params.units,
                        up=params.up,
                        progress=lambda **kw: ctx.progress(desc="batch", unit="object", **kw), cancel=ctx.cancel,
                        executor=params.executor_choice(), wait=params.wait, log=ctx.warn)
    ctx.log(f"{summary.done} done, {summary.skipped} already done, {summary.failed} failed; "
            f"manifest: {summary.manifest}")
    if summary.interrupted:
        ctx.warn("interrupted: run the same command again to finish")
    return summary
