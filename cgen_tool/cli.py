"""The ``cgen-tool`` command line: thin commands over :mod:`cgen_tool.operators`."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from . import __version__, operators
from .errors import CgenError
from .presets import preset_names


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
def eval_command(results_dir: Path, simulate: bool, json_path: Path | None) -> None:
    """Measure the grasps in a results folder: penetration volume, contact ratio,
    simulation displacement and diversity, per object and overall."""
    import json

    from tqdm import tqdm

    from .atomic import atomic_write
    from .evaluation import evaluate_folder, format_table

    summary = evaluate_folder(results_dir, simulate, progress=lambda xs: tqdm(xs, desc="eval", unit="object"))
    click.echo(format_table(summary))
    json_path = json_path or results_dir / "eval.json"
    with atomic_write(json_path, "w") as handle:
        json.dump(summary, handle, indent=1)
    click.echo(f"wrote {json_path}")


def main() -> None:
    """Entry point: user errors become one line on stderr and a non-zero exit, never a traceback."""
    try:
        cli.main(standalone_mode=False)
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
