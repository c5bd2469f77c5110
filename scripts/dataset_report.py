"""Contact sheet and summary of a synthesised grasp dataset (``cgen-tool synth --out DIR``).

    python scripts/dataset_report.py DIR [--validation VAL_DIR] \
        [--sheet docs/synthesis_contact_sheet.png] [--summary docs/synthesis_summary.md] [--workers 2]

The sheet shows 16 accepted grasps drawn at random (seeded), two views each, placed
relative to the hand so that the contacts are in sight: from the thumb side above the
back of the hand, and from the little-finger side below the palm, each turned about the
fingers where the object would hide the hand. The summary gives
counts, acceptance per template, the rejection reasons and the distributions of the
stored quality scores. With ``--validation``, a second dataset (synthesised on held-out
objects) is measured with the literature's definitions (:mod:`cgen_tool.measure.metrics`:
penetration volume, contact ratio, simulation displacement with gravity along -y,
diversity), as docs/architecture.md (section 8) describes.

A two-hand dataset (``cgen-tool synth --hands two``) gets a sheet of pairs, each from the
body's side (where the wrists are), a little above and from below, the right hand in the lighter
skin tone and the left in the darker, and a summary that counts pairs.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cgen_tool.render import scene as render  # noqa: E402
from cgen_tool.synth import store as dataset
from cgen_tool.evaluation import report as evaluation
from cgen_tool.core.hand_layout import POSE_DIM
from cgen_tool.hand.model import HandModel  # noqa: E402
from cgen_tool.results.folder import sample_views  # noqa: E402
from cgen_tool.core.paths import cache_dir  # noqa: E402
from cgen_tool.core.rotations import axis_angle_to_matrix  # noqa: E402

OBJECT = (0.55, 0.65, 0.85)
# Camera directions in the hand's canonical frame (x to the middle finger, palm facing -y,
# thumb on -z): the thumb side from above the back, the little-finger side from below.
VIEW_DIRECTIONS = (np.array([0.25, 0.55, -1.0]), np.array([0.35, -0.75, 0.9]))
# What the synthesised grasps on held-out objects must reach: (label, metric, bound, sense).
QUALITY_TARGETS = (
    ("penetration volume", "penetration_volume", 2.0, "≤"),
    ("contact ratio", "contact", 1.0, "≥"),
    ("simulation displacement", "simulation_displacement", 2.0, "≤"),
    ("pooled entropy", "entropy_pooled", 2.8, "≥"),
)


def posed(hand: HandModel, params: np.ndarray):
    p = torch.as_tensor(np.atleast_2d(params), dtype=hand.dtype)
    s = hand.shape_dim
    with torch.no_grad():
        return hand.skin(p[:, :POSE_DIM], p[:, POSE_DIM:POSE_DIM + s], p[:, POSE_DIM + s:])


# Turns about the hand's x axis (along the fingers), nearest first: they swing a view between
# the back of the hand and the palm, which is where an object held in the hand gets in the way.
TURNS_ABOUT_FINGERS = axis_angle_to_matrix(torch.tensor(
    [[math.radians(d), 0.0, 0.0] for d in (0, 45, -45, 90, -90, 135, -135, 180)], dtype=torch.float64)).numpy()


def grasp_views(hand: HandModel, mesh, params: np.ndarray, size=(320, 260)) -> list[np.ndarray]:
    """The grasp from the two views of VIEW_DIRECTIONS, each turned where the object hides the hand."""
    hp = posed(hand, params)
    verts = hp.vertices[0].numpy()
    rotation = hp.joint_rotations[0, 0].numpy()
    scene = render.Scene([render.RenderMesh(verts, hand.faces.numpy(), base_color=render.SKIN_COLOR),
                          render.RenderMesh(mesh.vertices, mesh.faces, base_color=OBJECT)])
    # frame the hand and the part of the object near it
    near = mesh.vertices[np.linalg.norm(mesh.vertices - verts.mean(0), axis=1) < 0.12]
    pts = np.concatenate([verts, near]) if len(near) else verts
    centre = 0.5 * (pts.min(0) + pts.max(0))
    radius = float(np.linalg.norm(pts - centre, axis=1).max())
    fov = 35.0
    distance = radius * 1.1 / math.sin(math.radians(fov) / 2)

    def camera(direction: np.ndarray) -> render.Camera:
        direction = rotation @ direction
        up = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.95 else rotation @ np.array([1.0, 0.0, 0.0])
        return render.Camera(eye=centre + distance * direction, target=centre, up=up, fov_deg=fov)

    candidates = [[camera(turn @ (d / np.linalg.norm(d))) for turn in TURNS_ABOUT_FINGERS] for d in VIEW_DIRECTIONS]
    return [scene.render(c, *size) for c in render.clearest_views(scene, candidates, mesh=0)]


def contact_sheet(folder: Path, out: Path, n: int = 16, seed: int = 0) -> list[str]:
    """Render ``n`` random accepted grasps (or pairs) of the dataset; returns their captions."""
    hand = HandModel.builtin("right")
    two = dataset.read_manifest(folder)["settings"].get("side") == "two"
    hands = {"right": hand, "left": hand.mirrored()}
    pool = []
    for obj in dataset.iter_objects(folder):
        pool += [(obj["name"], obj["spec"], k, obj["templates"][k]) for k in range(len(obj["params"]))]
    if not pool:
        raise SystemExit(f"{folder}: no accepted grasps to show")
    rng = np.random.default_rng(seed)
    chosen = [pool[i] for i in sorted(rng.choice(len(pool), size=min(n, len(pool)), replace=False))]
    meshes: dict[str, object] = {}
    images, labels = [], []
    for name, spec, k, template in chosen:
        if name not in meshes:
            meshes[name] = dataset.build_mesh(spec)
        obj = dataset.read_object(folder / dataset.file_name(name))
        if two:
            views = sample_views(meshes[name], dataset.row_grasps(obj["params"][k], hand.shape_dim), hands.get,
                                 size=(320, 260))
        else:
            views = grasp_views(hand, meshes[name], obj["params"][k])
        images += views
        labels += [f"{name} #{k}", template]
    render.write_png(out, render.contact_sheet(images, columns=8, labels=labels))
    return [f"{name} #{k} ({template})" for name, _, k, template in chosen]


def _distribution(values) -> str:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if not len(v):
        return "| - | - | - | - | - |"
    return (f"| {v.mean():.2f} | {np.median(v):.2f} | {np.quantile(v, 0.9):.2f} | {v.max():.2f} | {len(v)} |")


def summarise(folder: Path) -> tuple[list[str], dict]:
    manifest = dataset.read_manifest(folder)
    if manifest is None:
        raise SystemExit(f"{folder}: no manifest.json")
    objects = manifest["objects"]
    tried, accepted, rejected = Counter(), Counter(), Counter()
    families = Counter()
    grasps_per_object = []
    scores = defaultdict(list)
    failed = []
    worker_seconds = 0.0
    for name, record in objects.items():
        worker_seconds += record.get("seconds", 0.0)
        if record.get("status") == "failed":
            failed.append((name, record.get("error", "")))
            continue
        if record.get("status") != "done":
            continue
        stats = record.get("stats", {})
        tried.update(stats.get("tried", {}))
        accepted.update(stats.get("accepted", {}))
        rejected.update(stats.get("rejected", {}))
        grasps_per_object.append(record.get("grasps", 0))
        families[name.split("/")[-2] if "/" in name else "file"] += record.get("grasps", 0)
    for obj in dataset.iter_objects(folder):
        for k, score_name in enumerate(obj["score_names"]):
            scores[score_name] += obj["scores"][:, k].tolist()
    totals = manifest["totals"]
    settings = manifest["settings"]
    what = "pairs" if settings.get("side") == "two" else "grasps"
    runs = manifest.get("runs", [])
    timed = [r for r in runs if r.get("wall_seconds")]   # runs killed before this was recorded have no time
    wall = sum(r["wall_seconds"] for r in timed)
    commands = [r["command"] for r in runs if r.get("command")]
    pending = totals["objects"] - totals["done"] - totals["failed"]
    lines = [
        f"Dataset `{folder.name}`: {totals['done']} of {totals['objects']} objects done, {totals['failed']} failed, "
        f"{totals['grasps']} {what} ({settings['per_object']} asked per object, seed {settings['seed']})"
        + (f"; **in progress**, {pending} objects still to run." if pending > 0 else "."),
        "",
    ]
    if commands:
        lines += [f"Made with `{commands[0]}`" + (f" ({len(commands)} runs, resumed)" if len(commands) > 1 else "") + ".", ""]
    lines += [
        f"{what.capitalize()} per object: mean {np.mean(grasps_per_object or [0]):.1f}, "
        f"objects with none: {sum(g == 0 for g in grasps_per_object)}.",
    ]
    if wall > 0:
        workers = max((r.get("workers", 1) for r in timed), default=1)
        grasps = sum(r.get("grasps", 0) for r in timed)
        lines.append(f"Throughput: {grasps / wall * 60:.1f} accepted {what} per minute of wall time "
                     f"({workers} workers; {grasps} {what} in {wall / 60:.1f} min over the {len(timed)} of "
                     f"{len(runs)} runs with a recorded time). All objects: {worker_seconds / 60:.1f} worker-minutes.")
    lines += ["", "### Templates", "",
              f"| template | hypotheses | accepted | acceptance | share of {what} |", "|---|---:|---:|---:|---:|"]
    total_accepted = max(1, sum(accepted.values()))
    for t in sorted(set(tried) | set(accepted)):
        rate = accepted[t] / tried[t] if tried[t] else 0.0
        lines.append(f"| {t} | {tried[t]} | {accepted[t]} | {rate:.1%} | {accepted[t] / total_accepted:.1%} |")
    all_tried = sum(tried.values())
    lines.append(f"| **all** | {all_tried} | {sum(accepted.values())} | "
                 f"{sum(accepted.values()) / max(1, all_tried):.1%} | 100% |")
    lines += ["", "### Rejections (hypotheses)", "", "| reason | count | share |", "|---|---:|---:|"]
    for reason, count in rejected.most_common():
        lines.append(f"| {reason} | {count} | {count / max(1, all_tried):.1%} |")
    lines += ["", f"### {what.capitalize()} by object family", "", f"| family | {what} |", "|---|---:|"]
    lines += [f"| {f} | {c} |" for f, c in sorted(families.items())]
    lines += ["", f"### Score distributions (accepted {what})", "",
              "| score | mean | median | p90 | max | n |", "|---|---:|---:|---:|---:|---:|"]
    for score_name in ("max_depth_mm", "penetration_volume_cm3", "contact_parts", "touch_coverage",
                       "palm_distance_mm", "self_depth_mm", "sim_displacement_cm", "sim_pull_cm",
                       "sim_displacement_1s_cm"):
        if score_name in scores:
            lines.append(f"| {score_name} {_distribution(scores[score_name])}")
    if failed:
        lines += ["", "### Failed objects", ""] + [f"- `{n}`: {e}" for n, e in failed]
    return lines, {"tried": tried, "accepted": accepted}


def positive_int(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def progress_bar(description: str):
    """An ``evaluation.Progress`` drawing a tqdm bar."""
    return lambda results, n: tqdm(results, total=n, desc=description, unit="object")


def evaluate(folder: Path, per_object: int = 20, workers: int = 2) -> tuple[list[str], dict]:
    """The Evaluation section's metrics on a dataset's grasps (first ``per_object`` per object),
    cached per object (:func:`cgen_tool.evaluation.report.evaluate_objects`), so a rerun is quick."""
    started = time.perf_counter()
    items = list(dataset.object_grasps(folder, per_object))
    summary = evaluation.evaluate_objects(items, workers=workers, cache=cache_dir() / "evaluation",
                                          progress=progress_bar("evaluate"))
    print(f"evaluated {folder} in {(time.perf_counter() - started) / 60:.1f} min", flush=True)
    n = sum(len(grasps) for _, _, grasps in items)
    lines = [
        f"Measured on `{folder.name}` ({n} grasps on {len(summary) - 1} held-out objects, up to {per_object} "
        "each; gravity -y):",
        "",
    ]
    manifest = dataset.read_manifest(folder)
    commands = [r["command"] for r in manifest.get("runs", []) if r.get("command")]
    if commands:
        lines += [f"Synthesised with `{commands[0]}`.", ""]
    overall = summary["overall"]
    checks = []
    for label, key, bound, sign in QUALITY_TARGETS:
        value = overall.get(key, float("nan"))
        met = value <= bound if sign == "≤" else value >= bound
        checks.append(f"{label} {value:.2f} ({sign} {bound:g}: {'met' if met else 'NOT met'})")
    lines += ["Targets for the training data: " + "; ".join(checks) + ".", ""]
    return lines + evaluation.markdown_table(summary), summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="dataset folder (cgen-tool synth --out)")
    parser.add_argument("--validation", type=Path, help="a dataset on held-out objects to measure")
    parser.add_argument("--sheet", type=Path, default=ROOT / "docs" / "synthesis_contact_sheet.png")
    parser.add_argument("--summary", type=Path, default=ROOT / "docs" / "synthesis_summary.md")
    parser.add_argument("--seed", type=int, default=0, help="which grasps the sheet shows")
    parser.add_argument("--workers", type=positive_int, default=2, help="validation objects measured at once")
    args = parser.parse_args()
    torch.set_num_threads(1)
    captions = contact_sheet(args.folder, args.sheet, seed=args.seed)
    lines, _ = summarise(args.folder)
    two = dataset.read_manifest(args.folder)["settings"].get("side") == "two"
    if two:
        doc = ["# Synthesised two-hand pairs: summary", "",
               "Made by `scripts/dataset_report.py` from a `cgen-tool synth --hands two` dataset. Each pair template",
               "(`presets/grasps_two/`) places a right and a left hand where one body would hold the object (its",
               "layout: palms on the sides, wraps at the ends, body and cap, palms under), closes each hand as a",
               "one-hand grasp and keeps it only if it passes the one-hand filters (penetration ≤ 3 mm, contact",
               "on the template's parts, the palm where it should touch), and keeps the pair only if the hands",
               "are within 2 mm of each other at most, the right hand is on the body's right, the object stays",
               "put with both hands static (≤ 2 cm, simulated twice) and no near-duplicate pair was kept.",
               "", "## Training objects", ""] + lines
    else:
        doc = ["# Synthesised grasps: summary", "",
               "Made by `scripts/dataset_report.py` from a `cgen-tool synth` dataset. Grasp-taxonomy templates",
               "(`presets/grasps/`) are closed onto each object by optimisation against its SDF and kept only if",
               "penetration ≤ 3 mm, ≥ 3 parts touch including the thumb, the object stays put in pybullet",
               "under gravity and when pulled out of the hand (≤ 2 cm), and no near-duplicate was kept before.",
               "", "## Training objects", ""] + lines
    if args.validation:
        vlines, _ = evaluate(args.validation, workers=args.workers)
        doc += ["", "## Quality on validation objects", ""] + vlines + [
            "",
            "Notes: diversity is measured on all grasps pooled; an object's 20 grasps alone would fill the",
            "20 clusters one each, so the per-object table leaves it out. The 1 s horizon is large because the",
            "hand is static: pybullet resolves the small interpenetration in a few steps and leaves no grip",
            "force, so over a second most objects slide out unless caged or resting on the hand. It is",
            "reported, not filtered on (`cgen-tool synth --long-sim` stores it per grasp).",
        ]
    if not two:
        doc += _running_notes()
    sheet_note = ("16 random accepted pairs (seed {seed}), two views each from the body's side, where the wrists are: "
                  "a little above and from below; the right hand in the lighter skin tone, the left in the darker." if two else
                  "16 random accepted grasps (seed {seed}), two views each: thumb side from above the back of the hand, "
                  "little-finger side from below the palm, each turned about the fingers where the object would hide "
                  "the hand.").format(seed=args.seed)
    doc += ["", "## Contact sheet", "",
            f"`{args.sheet.relative_to(ROOT) if args.sheet.is_relative_to(ROOT) else args.sheet}`: {sheet_note}", ""]
    doc += [f"{i + 1}. {c}" for i, c in enumerate(captions)]
    from cgen_tool.core.atomic import atomic_write

    with atomic_write(args.summary, "w") as handle:
        handle.write("\n".join(doc) + "\n")
    print(f"wrote {args.sheet} and {args.summary}")


def _running_notes() -> list[str]:
    return ["", "## Running the full synthesis", "",
            "`make dataset` runs both splits and this report. In the background, resumable: `nohup cgen-tool synth",
            "--out data/synth --objects train:2199 --per-object 12 --workers 2 --checkpoint checkpoints/synth-train",
            "> synth.log 2>&1 &` (`train:N` takes the objects round-robin over the families, so a partial run is",
            "balanced). Run the same command again to resume (finished objects are skipped, failed ones too unless",
            "`--retry-failed`); `kill PID` or Ctrl-C stops it cleanly. The checkpoint holds every finished object's",
            "grasps in committable shards, so a fresh clone restores them and goes on. Then",
            "`cgen-tool maps data/synth --out data/maps.npz` computes the training maps."]


if __name__ == "__main__":
    main()
