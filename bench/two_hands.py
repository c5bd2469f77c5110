"""Benchmark and checks: two hands holding one object (``--side two``).

    python bench/two_hands.py [--objects 14] [--samples 20] [--model model/contactgen_two.pt]
                              [--reference data/synth_two_val] [--out DIR] [--workers 2]
                              [--sheet docs/images/two_hands.png] [--report docs/two_hands_eval.md]

Speed: times ``cgen-tool generate OBJ --side two -n SAMPLES`` end to end (a fresh process:
imports, model, solve, selection, stage, meshes, previews) on the first held-out two-hand
object, with its peak resident memory, against ``generate`` of as many one-hand grasps on the
bundled mug, measured in the same run.

Quality: ``batch --side two`` over one object of each of the first ``--objects`` families of
the library's ``two_val`` split, then ``eval`` of the results: the hand-hand, per-hand, drop-test and
diversity figures of the issue's checks, beside the synthesised pairs of the same objects
(``--reference``, a ``synth --hands two --objects two_val`` folder) where given. Writes a
contact sheet of the first pairs of each object (the object coloured where each hand touches
it: right red, left blue) and a Markdown report.

With several ``--seeds`` the batch runs once per seed (a fresh set of candidates each). The
pooled entropy and cluster size move from one set to the next by as much as the margins of
their checks (the cluster size by several cm), so those checks take the mean over the seeds,
and a table lists each seed's; every other figure is the first seed's.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import trimesh

ROOT = Path(__file__).resolve().parents[1]

from cgen_tool.app.operators.demo import DEMO_OBJECT  # noqa: E402
from cgen_tool.core.paths import cache_dir  # noqa: E402
from cgen_tool.core.types import sample_groups  # noqa: E402
from cgen_tool.objects.loading import load_object  # noqa: E402
from cgen_tool.evaluation import report as evaluation  # noqa: E402
from cgen_tool.hand.model import HandModel, hands_by_side  # noqa: E402
from cgen_tool.objects.library import build_object, library  # noqa: E402
from cgen_tool.render import scene as render  # noqa: E402
from cgen_tool.results.folder import GRASPS_FILE, OBJECT_FILE, sample_views  # noqa: E402
from cgen_tool.synth import store as dataset  # noqa: E402
from exporters.params import read_params  # noqa: E402

TARGET_S = 60.0
# (label, eval key, bound, sense) of the checks
CHECKS = (("hand-hand shared volume, mean (cm³)", "hand_hand_volume", 0.2, "≤"),
          ("pairs with the deepest hand-hand vertex within 2 mm", "hand_hand_depth_2mm", 0.95, "≥"),
          ("right hand: penetration into the object, mean (cm³)", "penetration_volume_right", 1.5, "≤"),
          ("left hand: penetration into the object, mean (cm³)", "penetration_volume_left", 1.5, "≤"),
          ("right hand: contact ratio (2 mm)", "contact_right", 0.97, "≥"),
          ("left hand: contact ratio (2 mm)", "contact_left", 0.97, "≥"),
          ("drop test with both hands, 0.15 s, mean (cm)", "simulation_displacement", 1.5, "≤"),
          ("entropy, all pairs pooled", "pair_entropy_pooled", 2.8, "≥"))


def cli(*args: str) -> tuple[float, float]:
    """Run ``cgen-tool ARGS`` in a fresh process: (wall seconds, the peak resident MiB of the
    largest process run so far: the first call's own peak)."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "cgen_tool.app.cli", *args], stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"cgen-tool {' '.join(args)} failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    return wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def held_out(n: int) -> list:
    """The first ``n`` families' first objects of the ``two_val`` split (three of each family)."""
    return library("two_val")[::3][:n]


def write_objects(folder: Path, n: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for spec in held_out(n):
        mesh = build_object(spec)
        path = folder / f"{spec.name.replace('/', '_')}.obj"
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(path)
        paths.append(path)
    return paths


def pair_pictures(folder: Path, hand_for, per_object: int = 2, size=(300, 240)) -> tuple[list, list]:
    """Two views of each of the first pairs of one results folder, the object coloured where
    each hand touches it."""
    obj = load_object(folder / OBJECT_FILE, units="m").mesh
    grasps = read_params(folder / GRASPS_FILE)
    images, labels = [], []
    for k, group in enumerate(sample_groups(grasps)[:per_object]):
        views = sample_views(obj, [grasps[i] for i in group], hand_for, size, show_touch=True)
        images += views
        labels += [f"{folder.name} #{k}"] * len(views)
    return images, labels


def reference_figures(folder: Path, names: list[str], per_object: int) -> dict | None:
    """The synthesised pairs' figures on the same objects, or None without a reference folder."""
    if folder is None or not (folder / dataset.MANIFEST).exists():
        return None
    items = [(name.replace("/", "_"), mesh, [g for pair in pairs for g in pair])
             for name, mesh, pairs in dataset.object_pairs(folder, per_object) if name in names]
    if not items:
        return None
    return evaluation.evaluate_objects(items, simulate=True, cache=cache_dir() / "evaluation")


DIVERSITY = ("pair_entropy_pooled", "pair_cluster_size_pooled")


def check_lines(overall: dict, reference: dict | None) -> list[str]:
    lines = ["| check | generated | synthesised | target | met |", "|---|---:|---:|---:|---|"]
    rows = list(CHECKS) + [("cluster size, all pairs pooled (cm)", "pair_cluster_size_pooled",
                            reference["overall"].get("pair_cluster_size_pooled") if reference else None, "≥")]
    for label, key, bound, sense in rows:
        value = overall.get(key, float("nan"))
        synthesised = reference["overall"].get(key, float("nan")) if reference else float("nan")
        met = "-" if bound is None else ("yes" if (value <= bound if sense == "≤" else value >= bound) else "NO")
        target = "-" if bound is None else f"{sense} {bound:.2f}"
        lines.append(f"| {label} | {value:.3f} | {synthesised:.3f} | {target} | {met} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=14,
                        help="held-out two-hand objects measured, one a family [14: all families]")
    parser.add_argument("--samples", type=int, default=20, help="pairs per object [20]")
    parser.add_argument("--model", type=Path, default=ROOT / "model" / "contactgen_two.pt")
    parser.add_argument("--reference", type=Path, default=ROOT / "data" / "synth_two_val",
                        help="the synthesised pairs of two_val (synth --hands two --objects two_val)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="keep the results here [default: a temporary folder]")
    parser.add_argument("--sheet", type=Path, default=ROOT / "docs" / "images" / "two_hands.png")
    parser.add_argument("--report", type=Path, help="write the figures as Markdown here")
    parser.add_argument("--skip-speed", action="store_true", help="only the quality checks")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="candidate sets, one batch each; the diversity checks take their mean [0]")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_two_hands_") as temp:
        root = args.out or Path(temp)
        assets = write_objects(root / "objects", args.objects)
        seeds = f" --seeds {' '.join(map(str, args.seeds))}" if len(args.seeds) > 1 else ""
        lines = [f"`python bench/two_hands.py --objects {args.objects} --samples {args.samples}{seeds}`, model "
                 f"`{args.model.name}`, {os.cpu_count()} cores.", ""]
        if not args.skip_speed:
            mug = build_object(next(s for s in library("val") if s.name == DEMO_OBJECT))
            mug_file = root / "mug.obj"
            trimesh.Trimesh(mug.vertices, mug.faces, process=False).export(mug_file)
            two_s, two_mib = cli("generate", str(assets[0]), "--units", "m", "--side", "two", "-n",
                                 str(args.samples), "--model", str(args.model), "--out", str(root / "speed_two"))
            one_s, _ = cli("generate", str(mug_file), "--units", "m", "-n", str(args.samples),
                           "--out", str(root / "speed_one"))
            speed = (f"{args.samples} pairs on {assets[0].stem}, end to end in a fresh process: {two_s:.1f} s "
                     f"({two_s / TARGET_S:.2f} of the {TARGET_S:.0f} s target), peak resident memory "
                     f"{two_mib:.0f} MiB; {args.samples} one-hand grasps on the mug in the same run: {one_s:.1f} s "
                     f"(ratio {two_s / one_s:.2f}).")
            print(speed, flush=True)
            lines += [speed, ""]

        summaries, minutes = {}, {}
        for seed in args.seeds:
            results = root / ("results" if seed == args.seeds[0] else f"results_seed{seed}")
            started = time.perf_counter()
            cli("batch", str(root / "objects"), "--units", "m", "--side", "two", "-n", str(args.samples),
                "--model", str(args.model), "--workers", str(args.workers), "--no-previews", "--seed", str(seed),
                "--out", str(results))
            minutes[seed] = (time.perf_counter() - started) / 60
            cli("eval", str(results), "--workers", str(args.workers))
            summaries[seed] = json.loads((results / "eval.json").read_text())
        summary = summaries[args.seeds[0]]
        overall = dict(summary["overall"])
        overall.update({key: sum(s["overall"][key] for s in summaries.values()) / len(summaries) for key in DIVERSITY})
        names = [spec.name for spec in held_out(args.objects)]
        reference = reference_figures(args.reference, names, args.samples)
        n_pairs = sum(len(sample_groups(read_params(f / GRASPS_FILE)))
                      for f in sorted((root / "results").iterdir()) if (f / GRASPS_FILE).exists())
        lines += [f"{n_pairs} generated pairs on {len(summary) - 1} held-out objects "
                  f"({minutes[args.seeds[0]]:.1f} min with {args.workers} workers, seed {args.seeds[0]}):", ""]
        lines += check_lines(overall, reference)
        if len(args.seeds) > 1:
            lines += ["", f"Entropy and cluster size above: the mean over {len(args.seeds)} candidate sets.", "",
                      "| seed | entropy | cluster size (cm) |", "|---:|---:|---:|"]
            lines += [f"| {seed} | {s['overall'][DIVERSITY[0]]:.3f} | {s['overall'][DIVERSITY[1]]:.2f} |"
                      for seed, s in summaries.items()]
        lines += ["", *evaluation.markdown_table(summary, reference, "synthesised")]
        print("\n".join(lines))

        hand_for = hands_by_side(HandModel.builtin("right"))
        images, labels = [], []
        for folder in sorted(p for p in (root / "results").iterdir() if (p / GRASPS_FILE).exists()):
            more, names_ = pair_pictures(folder, hand_for)
            images += more
            labels += names_
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        render.write_png(args.sheet, render.contact_sheet(images, columns=8, labels=labels))
        print(f"wrote {args.sheet}")
        if args.report:
            args.report.write_text("\n".join(["# Two hands on one object: generated pairs", "", *lines, "",
                                              f"![generated pairs]({os.path.relpath(args.sheet.resolve(), args.report.resolve().parent)})",
                                              ""]))
            print(f"wrote {args.report}")


if __name__ == "__main__":
    main()
