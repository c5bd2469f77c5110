"""The ``cgen-tool`` command line: thin commands over :mod:`cgen_tool.app.operators`."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path

import click

from cgen_tool import __version__
from cgen_tool.app import operators
from cgen_tool.core.errors import CgenError
from cgen_tool.synth.store import synth_command
from cgen_tool.synth.grab import grab_import_command
from cgen_tool.learn.maps_build import maps_command
from cgen_tool.objects.library import objects_command
from cgen_tool.learn.training import train_command
from cgen_tool.core.presets import preset_names


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cgen-tool")
def cli() -> None:
    """Hand-object and hand-hand interactions on demand (ContactGen), with USD export
    and headless previews."""


@cli.command()
@click.option("--pose", "pose", default="relaxed", show_default=True,
              help=f"Pose preset ({', '.join(preset_names('poses'))}) or a JSON pose file.")
@click.option("--side", type=click.Choice(["right", "left"]), default="right", show_default=True)
@click.option("--shape", default="average", show_default=True,
              help=f"Hand-shape preset ({', '.join(preset_names('hands'))}).")
@click.option("--hand", "hand_kind", type=click.Choice(["builtin", "mano"]), default="builtin", show_default=True,
              help="The built-in MakeHuman-derived hand, or your own MANO model.")
@click.option("--mano-dir", type=click.Path(path_type=Path), help="Folder with MANO_RIGHT.pkl / MANO_LEFT.pkl.")
@click.option("--format", "formats", default="obj,ply,glb", show_default=True,
              help="Comma-separated mesh formats to write.")
@click.option("--preview/--no-preview", default=True, show_default=True, help="Also render a PNG preview.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/hand"), show_default=True)
def hand(pose: str, side: str, shape: str, hand_kind: str, mano_dir: Path | None, formats: str,
         preview: bool, out_dir: Path) -> None:
    """Pose the hand from a preset or pose file and write meshes and a preview."""
    model = operators.make_hand(side, hand_kind, mano_dir)
    posed = operators.pose_hand(model, pose, shape)
    stem = f"hand_{side}_{Path(pose).stem}"
    fmts = tuple(f.strip().lower() for f in formats.split(",") if f.strip())
    for path in operators.export_posed_hand(model, posed, out_dir, stem, fmts, preview):
        click.echo(f"wrote {path}")


@cli.command()
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True)
def demo(out_dir: Path) -> None:
    """Run the pipeline on built-in inputs and write meshes and previews."""
    from tqdm import tqdm

    written = operators.run_demo(out_dir, progress=lambda jobs: tqdm(jobs, desc="demo", unit="hand"))
    click.echo(f"wrote {len(written)} files under {out_dir} (overview: {out_dir / 'hands.png'})")


@cli.command(name="eval")
@click.argument("results_dir", type=click.Path(path_type=Path))
@click.option("--simulate/--no-simulate", default=True, show_default=True,
              help="Run the pybullet stability test (0.15 s and 1 s); slower.")
@click.option("--json", "json_path", type=click.Path(path_type=Path),
              help="Where to write the metrics as JSON [default: RESULTS_DIR/eval.json].")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Objects measured at once, one process each.")
def eval_command(results_dir: Path, simulate: bool, json_path: Path | None, workers: int) -> None:
    """Measure the grasps in a results folder: penetration volume, contact ratio,
    simulation displacement and diversity, per object and overall.

    Each object's figures are cached (CGEN_TOOL_CACHE, default ~/.cache/cgen-tool) under
    a key of its mesh and grasps, so an interrupted or repeated run measures only what changed."""
    import json

    from tqdm import tqdm

    from cgen_tool.core.atomic import atomic_write
    from cgen_tool.evaluate.report import evaluate_folder, format_table
    from cgen_tool.core.paths import cache_dir

    summary = evaluate_folder(results_dir, simulate, workers=workers, cache=cache_dir() / "evaluation",
                              progress=lambda results, n: tqdm(results, total=n, desc="eval", unit="object"))
    click.echo(format_table(summary))
    json_path = json_path or results_dir / "eval.json"
    with atomic_write(json_path, "w") as handle:
        json.dump(summary, handle, indent=1)
    click.echo(f"wrote {json_path}")


def generation_options(command: Callable) -> Callable:
    """The options `generate` and `batch` share."""
    options = [
        click.option("-n", "--samples", type=click.IntRange(1, 1000), default=20, show_default=True,
                     help="Grasps per object."),
        click.option("--side", type=click.Choice(["right", "left", "both"]), default="right", show_default=True,
                     help="Which hand; 'both' alternates right and left samples."),
        click.option("--seed", type=int, default=0, show_default=True),
        click.option("--lock", type=click.Choice(["contact", "contact+part"]),
                     help="Keep the first sample's contact (and part) code and vary the rest."),
        click.option("--preset", type=click.Choice(preset_names("solver")), default="balanced", show_default=True,
                     help="Solver quality."),
        click.option("--candidates", type=click.FloatRange(min=1.0), default=3.0, show_default=True,
                     help="Solve this many times the samples and keep the grasps that hold the object best "
                          "in a drop test (1: keep every solved sample)."),
        click.option("--model", "model_path", type=click.Path(path_type=Path),
                     help="A trained model file [default: the shipped model]."),
        click.option("--units", type=click.Choice(["m", "cm", "mm", "in"]), help="Units of the assets (default: detect)."),
        click.option("--export-preset", default="blender", show_default=True,
                     help=f"USD target ({', '.join(preset_names('export'))})."),
        click.option("--stage-format", type=click.Choice(["usda", "usdc"]), default="usda", show_default=True),
        click.option("--mesh-format", type=click.Choice(["obj", "ply", "glb"]), default="obj", show_default=True),
        click.option("--previews/--no-previews", default=True, show_default=True, help="Render preview sheets."),
        click.option("--turntable", is_flag=True, help="Also render a turntable GIF per object."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _export_options(export_preset, stage_format, mesh_format, previews, turntable):
    from cgen_tool.results.folder import ExportOptions

    return ExportOptions(export_preset=export_preset, stage_format=stage_format, mesh_format=mesh_format,
                         previews=previews, turntable=turntable)


@cli.command()
@click.argument("object_path", metavar="OBJECT", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/generate"), show_default=True)
@generation_options
def generate(object_path: Path, out_dir: Path, samples: int, side: str, seed: int, lock: str | None, preset: str,
             candidates: float, model_path: Path | None, units: str | None, export_preset: str, stage_format: str,
             mesh_format: str, previews: bool, turntable: bool) -> None:
    """Generate grasps for one object (OBJ, PLY, STL, OFF, GLB/GLTF or USD) and write a USD
    stage, meshes, parameters and previews under OUT/<object name>/."""
    from cgen_tool.objects.loading import load_object
    from cgen_tool.core.atomic import check_writable_dir
    from cgen_tool.app.batch import Worker
    from cgen_tool.generate.pipeline import GenerateRequest, generate_grasps, load_generator
    from cgen_tool.results.folder import check_options, write_object_results
    from cgen_tool.contact.solver import ContactSolver

    options = _export_options(export_preset, stage_format, mesh_format, previews, turntable)
    check_options(options)
    check_writable_dir(out_dir)
    loaded = load_object(object_path, units=units)
    if loaded.note:
        click.echo(f"{object_path}: {loaded.note}", err=True)
    model = load_generator(model_path)
    worker = Worker()
    request = GenerateRequest(samples=samples, side=side, seed=seed, lock=lock, preset=preset, candidates=candidates)
    grasps = generate_grasps(loaded.mesh, model, ContactSolver(worker.hand_for("right")), request)
    folder = write_object_results(out_dir, object_path.stem, loaded.mesh, grasps, worker.hand_for, options)
    click.echo(f"wrote {len(grasps)} grasps to {folder}")


@cli.command()
@click.argument("input_dir", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Results folder.")
@click.option("--source", "source_dir", type=click.Path(path_type=Path),
              help="Export grasp parameter files (<name>.json or <name>/grasps.json) instead of generating.")
@click.option("--workers", type=click.IntRange(1, 64), default=2, show_default=True)
@generation_options
def batch(input_dir: Path, out_dir: Path, source_dir: Path | None, workers: int, samples: int, side: str, seed: int,
          lock: str | None, preset: str, candidates: float, model_path: Path | None, units: str | None,
          export_preset: str, stage_format: str, mesh_format: str, previews: bool, turntable: bool) -> None:
    """Generate (or export) grasps for every object in INPUT_DIR: a USD stage, meshes,
    parameters and previews per object, and a manifest. Resumes where a previous run stopped.

    Exit status: 0 all done, 3 some objects failed (see the manifest), 130 interrupted."""
    from tqdm import tqdm

    from cgen_tool.app.batch import GenerateSource, ParamsSource, run_batch
    from cgen_tool.generate.pipeline import GenerateRequest, load_generator

    if source_dir is not None:
        source = ParamsSource(source_dir)
    else:
        load_generator(model_path)  # fail now, not once per object, when there is no model
        source = GenerateSource(GenerateRequest(samples=samples, side=side, seed=seed, lock=lock, preset=preset,
                                                candidates=candidates), model_path)
    options = _export_options(export_preset, stage_format, mesh_format, previews, turntable)
    summary = run_batch(input_dir, out_dir, source, options, workers, units,
                        progress=lambda **kw: tqdm(desc="batch", unit="object", **kw))
    click.echo(f"{summary.done} done, {summary.skipped} already done, {summary.failed} failed; "
               f"manifest: {summary.manifest}")
    if summary.interrupted:
        click.echo("interrupted: run the same command again to finish", err=True)
        sys.exit(130)
    if summary.failed:
        sys.exit(3)


cli.add_command(objects_command)
cli.add_command(train_command, name="train")
cli.add_command(synth_command, name="synth")
cli.add_command(grab_import_command, name="grab-import")
cli.add_command(maps_command, name="maps")


def main() -> None:
    """Entry point: user errors become one line on stderr and a non-zero exit, never a traceback."""
    # trimesh reports the fallbacks it recovers from as warnings with a traceback attached.
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        cli.main(prog_name="cgen-tool", standalone_mode=False)
    except CgenError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
