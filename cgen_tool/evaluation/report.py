"""Measure grasps with the literature's yardsticks, per object and overall.

A results folder holds one subfolder per object with ``grasps.json`` (parameters, see
:mod:`exporters.params`) and the object mesh ``object.obj`` in metres, as written by
``cgen-tool generate`` and ``cgen-tool batch``. Scenes are Y-up, so gravity is -y.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import inspect
import sys
import warnings
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sized

import numpy as np

from cgen_tool.hand import asset as hand_asset
from cgen_tool.hand import model as hand_model
from cgen_tool.measure import metrics, physics
from cgen_tool.core import hand_layout, rotations
from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.cancel import CancelToken
from cgen_tool.core.errors import CgenError, CgenWarning
from cgen_tool.core.geometry import joined_meshes
from cgen_tool.core.executor import ExecutorChoice, Failure, in_order, running_on
from cgen_tool.core.types import Grasp, ObjectMesh, sample_groups
from cgen_tool.results.folder import GRASPS_FILE, OBJECT_FILE
from cgen_tool.hand.asset import BUILTIN_ASSET
from cgen_tool.hand.model import HandModel, hands_by_side, right_hand_keypoints
from cgen_tool.core.paths import model_dir

GRASP_TYPE = ("thumb_opposition", "fingers_in_contact", "palm_contact", "open_palm")
HOLD = ("hold_directions", "held_all_six", "held_three", "held_down")


def evaluate_grasps(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                    simulate: bool = True, hold: bool = False) -> dict[str, object]:
    """Per-grasp penetration (cm³), contact (strict and 2 mm), simulation displacement (cm,
    0.15 s and 1 s), the grasp type (:func:`metrics.grasp_type`: thumb opposition, fingers
    in contact, palm contact, resting on an open palm), with ``hold`` the six-direction hold
    test (:func:`physics.hold_test`: directions held, held in all six, in at least three,
    along down), and the object's diversity (entropy, cluster size in cm) where
    :func:`metrics.informative_diversity` gives one; the keypoints are kept for pooling."""
    out: dict[str, list[float]] = {k: [] for k in ("penetration_volume", "contact", "contact_2mm", *GRASP_TYPE)}
    if simulate:
        out["simulation_displacement"], out["simulation_displacement_1s"] = [], []
    if hold:
        out.update({k: [] for k in HOLD})
    keypoints = []
    with physics.DropTest(obj.vertices, obj.faces) if simulate or hold else contextlib.nullcontext() as drop:
        for index, grasp in enumerate(grasps):
            hand = hand_for(grasp.side)
            hand.check_fits(grasp, f"{obj.source or obj.name}: grasp {index}")
            posed = hand.skin_grasp(grasp)
            verts, faces = posed.vertices[0].numpy().astype(np.float64), hand.faces.numpy()
            try:
                out["penetration_volume"].append(metrics.penetration_volume(verts, faces, obj.vertices, obj.faces))
            except ValueError as exc:
                raise CgenError(f"{obj.source or obj.name}: {exc}")
            gap = metrics.contact_distance(verts, obj.vertices, obj.faces)
            out["contact"].append(float(gap <= 0.0))
            out["contact_2mm"].append(float(gap <= metrics.CONTACT_TOLERANCE_M))
            kind = metrics.grasp_type(verts, hand.part_labels.numpy(), posed.keypoints[0].numpy(), obj.vertices,
                                      obj.faces)
            out["thumb_opposition"].append(float(kind.thumb_opposition))
            out["fingers_in_contact"].append(float(kind.fingers_in_contact))
            out["palm_contact"].append(float(kind.palm_contact))
            out["open_palm"].append(float(kind.open_palm))
            if simulate:
                short, long = drop.displacement(verts, faces, (physics.DROP_STEPS, 240), physics.GRAVITY)
                out["simulation_displacement"].append(short)
                out["simulation_displacement_1s"].append(long)
            if hold:
                _add_hold(out, physics.hold_test(drop, verts, faces, hand.part_labels.numpy()))
            keypoints.append(right_hand_keypoints(posed, grasp.side))
    result: dict[str, object] = dict(out)
    result["keypoints"] = np.stack(keypoints)
    diverse = metrics.informative_diversity(result["keypoints"])
    if diverse is not None:
        result["entropy"], result["cluster_size"] = diverse
    return result


def _add_hold(out: dict[str, list[float]], held: physics.HoldTest) -> None:
    out["hold_directions"].append(float(held.directions_held))
    out["held_all_six"].append(float(held.directions_held == len(physics.HOLD_DIRECTIONS)))
    out["held_three"].append(float(held.directions_held >= 3))
    out["held_down"].append(float(held.held_down))


PAIR_FIGURES = ("hand_hand_volume", "hand_hand_depth", "hand_hand_depth_2mm", "penetration_volume_right",
                "penetration_volume_left", "contact_right", "contact_left")


def two_hand_pairs(grasps: list[Grasp]) -> list[tuple[Grasp, Grasp]] | None:
    """The grasps as (right, left) two-hand pairs when every sample is one
    (:func:`~cgen_tool.core.types.sample_groups`), else None: one-hand grasps."""
    groups = sample_groups(grasps)
    if not groups or any(len(group) != 2 for group in groups):
        return None
    return [(grasps[i], grasps[j]) for i, j in groups]


def evaluate_pairs(obj: ObjectMesh, pairs: list[tuple[Grasp, Grasp]], hand_for: Callable[[str], HandModel],
                   simulate: bool = True, hold: bool = False) -> dict[str, object]:
    """Per two-hand pair (right, left): the hands' shared volume (cm³) and deepest vertex in each
    other (mm, and whether within 2 mm), each hand's penetration volume into the object (cm³)
    and contact (within 2 mm), the drop test with both hands static (cm, 0.15 s), with ``hold``
    the six-direction hold test of both hands together, and the pairs' diversity
    (:func:`metrics.pair_diversity`) where there are enough of them."""
    out: dict[str, list[float]] = {k: [] for k in PAIR_FIGURES}
    if simulate:
        out["simulation_displacement"] = []
    if hold:
        out.update({k: [] for k in HOLD})
    keypoints: dict[str, list[np.ndarray]] = {"right": [], "left": []}
    parts = physics.joined_parts([hand_for(side).part_labels.numpy() for side in ("right", "left")])
    with physics.DropTest(obj.vertices, obj.faces) if simulate or hold else contextlib.nullcontext() as drop:
        for index, pair in enumerate(pairs):
            meshes = {}
            for grasp, side in zip(pair, ("right", "left")):
                if grasp.side != side:
                    raise CgenError(f"{obj.source or obj.name}: pair {index}: its {side} hand is a {grasp.side} one")
                hand = hand_for(side)
                hand.check_fits(grasp, f"{obj.source or obj.name}: pair {index}")
                posed = hand.skin_grasp(grasp)
                meshes[side] = (posed.vertices[0].numpy().astype(np.float64), hand.faces.numpy())
                keypoints[side].append(posed.keypoints[0].numpy().astype(np.float64))
                try:
                    out[f"penetration_volume_{side}"].append(metrics.penetration_volume(*meshes[side], obj.vertices,
                                                                                        obj.faces))
                except ValueError as exc:
                    raise CgenError(f"{obj.source or obj.name}: {exc}")
                gap = metrics.contact_distance(meshes[side][0], obj.vertices, obj.faces)
                out[f"contact_{side}"].append(float(gap <= metrics.CONTACT_TOLERANCE_M))
            between = metrics.hand_hand_penetration(*meshes["right"], *meshes["left"])
            out["hand_hand_volume"].append(between.volume_cm3)
            out["hand_hand_depth"].append(between.depth_mm)
            out["hand_hand_depth_2mm"].append(float(between.depth_mm <= 2.0))
            both, faces = joined_meshes([meshes["right"], meshes["left"]])
            if simulate:
                moved = drop.displacement(both, faces, (physics.DROP_STEPS,), physics.GRAVITY)[0]
                out["simulation_displacement"].append(moved)
            if hold:
                _add_hold(out, physics.hold_test(drop, both, faces, parts))
    result: dict[str, object] = dict(out)
    result["keypoints_right"], result["keypoints_left"] = (np.stack(keypoints[s]) for s in ("right", "left"))
    if len(pairs) > metrics.DIVERSITY_CLUSTERS:
        result["entropy"], result["cluster_size"] = metrics.pair_diversity(result["keypoints_right"],
                                                                           result["keypoints_left"])
    return result


# What the figures are computed by, besides each object's own mesh and grasps: a cached
# result is reused only while all of these are unchanged.
MEASURING_MODULES = (metrics, physics, hand_model, hand_asset, hand_layout, rotations)
MEASURING_LIBRARIES = ("numpy", "scipy", "torch", "open3d", "trimesh", "pybullet")

Progress = Callable[[Iterable, "int | None"], Iterable]   # (results, how many) -> the same, with a progress bar


def _measuring_digest() -> bytes:
    digest = hashlib.sha256()
    for module in (*MEASURING_MODULES, sys.modules[__name__]):
        digest.update(inspect.getsource(module).encode())
    for library in MEASURING_LIBRARIES:
        digest.update(f"{library}=={importlib.metadata.version(library)}".encode())
    digest.update((model_dir() / BUILTIN_ASSET).read_bytes())
    return digest.digest()


def _result_key(base: bytes, obj: ObjectMesh, grasps: list[Grasp], simulate: bool, hold: bool) -> str:
    digest = hashlib.sha256(base)
    digest.update(repr((simulate, hold, physics.GRAVITY, len(grasps))).encode())
    arrays = [np.asarray(obj.vertices, np.float64), np.asarray(obj.faces, np.int64)]
    for grasp in grasps:
        digest.update(f"{grasp.side} {grasp.sample}".encode())
        arrays += [np.asarray(a, np.float64) for a in (grasp.pose, grasp.shape, grasp.trans)]
    for array in arrays:            # shapes too, so that no two inputs hash the same bytes
        digest.update(repr(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:24]


def _read_result(path: Path) -> dict[str, object] | None:
    """A stored result, or None: not stored yet, or unreadable (said, then measured again)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        warnings.warn(f"{path}: unreadable evaluation cache file ({exc.__class__.__name__}); measuring again",
                      CgenWarning)
        return None


def _measure(obj: ObjectMesh, grasps: list[Grasp], simulate: bool, hold: bool, path: Path | None,
             hand_for: Callable[[str], HandModel] | None = None) -> dict[str, object]:
    """:func:`evaluate_grasps`, or :func:`evaluate_pairs` for two-hand pairs, stored at ``path``
    as soon as it is known (a cache that cannot be written is skipped). Run in the pool's
    workers, or here without one."""
    hand_for = hand_for or hands_by_side(HandModel.builtin("right"))
    pairs = two_hand_pairs(grasps)
    result = (evaluate_grasps(obj, grasps, hand_for, simulate, hold) if pairs is None
              else evaluate_pairs(obj, pairs, hand_for, simulate, hold))
    if path is not None:
        _store_result(path, result)
    return result


def _store_result(path: Path, result: dict[str, object]) -> None:
    try:
        with atomic_write(path) as handle:
            np.savez(handle, **{k: np.asarray(v) for k, v in result.items()})
    except (OSError, CgenError) as exc:
        warnings.warn(f"{path}: cannot store the evaluation ({exc}); it will be measured again next time",
                      CgenWarning)


def _measure_task(task: tuple[ObjectMesh, list[Grasp], bool, bool, Path | None]) -> dict[str, object]:
    return _measure(*task)


def _evaluated(items: Iterable[tuple[str, ObjectMesh, list[Grasp]]], simulate: bool, workers: int,
               cache: Path | None, cancel: CancelToken | None = None, failures: dict[str, str] | None = None,
               executor: ExecutorChoice | None = None, hold: bool = False
               ) -> Iterator[tuple[str, dict[str, object] | None]]:
    """``(name, evaluate_grasps or evaluate_pairs result)`` in the order of ``items`` (None for an object
    without grasps, or one whose measuring failed and is recorded in ``failures``): from
    ``cache`` where an earlier run stored it, else measured, by ``workers`` one-thread
    processes when there are several (or on the Ray cluster ``executor`` chooses, whose
    workers cannot write this machine's cache: their results are stored here)."""
    base = _measuring_digest() if cache is not None else b""
    items = list(items)
    known: dict[int, dict[str, object] | None] = {}
    tasks, paths, index_of = [], [], []
    for k, (name, obj, grasps) in enumerate(items):
        path = cache / f"{_result_key(base, obj, grasps, simulate, hold)}.npz" if cache is not None and grasps else None
        stored = _read_result(path) if path is not None else None
        if not grasps or stored is not None:
            known[k] = stored
        else:
            tasks.append((obj, grasps, simulate, hold))
            paths.append(path)
            index_of.append(k)
    following = 0
    with running_on(executor, workers, threads=1 if workers > 1 else None) as pool:
        tasks = [(*task, path if pool.shares_files else None) for task, path in zip(tasks, paths)]
        for j, outcome in in_order(pool.map_unordered(_measure_task, tasks, cancel), len(tasks)):
            if isinstance(outcome, Failure):
                message = f"{items[index_of[j]][0]}: measuring failed ({outcome.error})"
                if failures is None:
                    raise CgenError(message)
                failures[items[index_of[j]][0]] = message
                outcome = None
            elif not pool.shares_files and paths[j] is not None:
                _store_result(paths[j], outcome)
            known[index_of[j]] = outcome
            while following in known:
                yield items[following][0], known.pop(following)
                following += 1
    for k in sorted(known):
        yield items[k][0], known[k]


def evaluate_objects(items: Iterable[tuple[str, ObjectMesh, list[Grasp]]], simulate: bool = True,
                     workers: int = 1, cache: Path | None = None, progress: Progress | None = None,
                     cancel: CancelToken | None = None, failures: dict[str, str] | None = None,
                     executor: ExecutorChoice | None = None, hold: bool = False) -> dict[str, dict[str, float]]:
    """``(name, object, grasps)`` triples -> :func:`metrics.summarise`'s per-object and overall
    figures, with the diversity of all grasps pooled in ``overall`` (``entropy_pooled``,
    ``cluster_size_pooled``: the papers' figures, measured over a whole test set; absent
    where :func:`metrics.informative_diversity` gives none). An object whose grasps are
    two-hand pairs gets :func:`evaluate_pairs`' figures, and the pairs are pooled apart
    (``pair_entropy_pooled``, ``pair_cluster_size_pooled``).

    ``workers`` > 1 measures objects in that many processes (``executor``: or on Ray). With a ``cache`` folder each
    object's measurements are stored there, keyed by its mesh, its grasps and the code
    and hand that measured them, so an interrupted evaluation resumes and a repeated one
    (the same validation grasps in two reports) costs nothing. ``progress`` sees each
    object as its measurements come in. With ``failures``, an object whose measuring fails
    is recorded there (name: one-line error) and the others are measured; without, it
    stops the evaluation.
    """
    results = _evaluated(items, simulate, workers, cache, cancel, failures, executor, hold)
    if progress is not None:
        results = progress(results, len(items) if isinstance(items, Sized) else None)
    per_object, pooled, pooled_pairs = {}, [], ([], [])
    for name, result in results:
        if result is None:
            continue
        result = dict(result)
        if "keypoints" in result:
            pooled.append(result.pop("keypoints"))
        else:
            pooled_pairs[0].append(result.pop("keypoints_right"))
            pooled_pairs[1].append(result.pop("keypoints_left"))
        per_object[name] = result
    if not per_object:
        raise CgenError(next(iter(failures.values())) if failures else "no grasps to evaluate")
    summary = metrics.summarise(per_object)
    overall = summary["overall"]
    diverse = metrics.informative_diversity(np.concatenate(pooled)) if pooled else None
    if diverse is not None:
        overall["entropy_pooled"], overall["cluster_size_pooled"] = diverse
    right, left = (np.concatenate(k) if k else np.zeros((0, 21, 3)) for k in pooled_pairs)
    if len(right) > metrics.DIVERSITY_CLUSTERS:
        overall["pair_entropy_pooled"], overall["pair_cluster_size_pooled"] = metrics.pair_diversity(right, left)
    return summary


def evaluate_folder(results_dir: Path, simulate: bool = True, progress: Progress | None = None, workers: int = 1,
                    cache: Path | None = None, cancel: CancelToken | None = None,
                    failures: dict[str, str] | None = None, executor: ExecutorChoice | None = None,
                    hold: bool = False) -> dict[str, dict[str, float]]:
    """Evaluate every object subfolder of a results folder (see :func:`evaluate_objects`).

    With ``failures``, an object folder that cannot be read (a corrupt mesh or grasp file,
    grasps of another hand) is recorded there and the rest are measured; without, the
    first such folder stops the evaluation before any measuring."""
    from exporters.params import read_params

    from cgen_tool.objects.loading import load_object

    results_dir = Path(results_dir)
    folders = sorted(p for p in results_dir.iterdir() if (p / GRASPS_FILE).exists()) if results_dir.is_dir() else []
    if not folders:
        raise CgenError(f"{results_dir}: no object folders with {GRASPS_FILE} to evaluate")
    hand_for = hands_by_side(HandModel.builtin("right"))
    items = []
    for folder in folders:   # all read and checked first, so a bad file is found before any measuring
        try:
            grasps = read_params(folder / GRASPS_FILE)
            for index, grasp in enumerate(grasps):
                hand_for(grasp.side).check_fits(grasp, f"{folder / GRASPS_FILE}: grasp {index}")
            items.append((folder.name, load_object(folder / OBJECT_FILE, units="m").mesh, grasps))
        except CgenError as exc:
            if failures is None:
                raise
            failures[folder.name] = str(exc)
    if not items:
        raise CgenError(next(iter(failures.values())) if failures else f"{results_dir}: nothing to evaluate")
    return evaluate_objects(items, simulate, workers, cache, progress, cancel, failures, executor, hold)


# The entropy's ceiling, as the tables print it beside the pooled figure.
MAX_ENTROPY = f"max ln {metrics.DIVERSITY_CLUSTERS} = {np.log(metrics.DIVERSITY_CLUSTERS):.2f}"


def format_table(summary: dict[str, dict[str, float]]) -> str:
    """A fixed-width table, one row per object and the overall row last, then the pooled diversity."""
    columns = [("penetration_volume", "pen cm³"), ("contact", "contact"), ("contact_2mm", "c@2mm"),
               ("penetration_volume_right", "R pen cm³"), ("penetration_volume_left", "L pen cm³"),
               ("contact_right", "R c@2mm"), ("contact_left", "L c@2mm"), ("hand_hand_volume", "RL cm³"),
               ("hand_hand_depth", "RL mm"), ("hand_hand_depth_2mm", "RL <=2mm"),
               ("simulation_displacement", "sim cm"), ("simulation_displacement_1s", "sim1s cm"),
               ("thumb_opposition", "thumb opp"), ("open_palm", "open palm"), ("held_all_six", "held 6"),
               ("held_three", "held >=3"), ("entropy", "entropy"), ("cluster_size", "clus cm")]
    columns = [(k, label) for k, label in columns if any(k in row for row in summary.values())]
    width = max(12, *(len(name) for name in summary))
    lines = [f"{'object':<{width}} " + " ".join(f"{label:>9}" for _, label in columns)]
    for name, row in summary.items():
        cells = " ".join(f"{row[k]:>9.3f}" if k in row else f"{'-':>9}" for k, _ in columns)
        lines.append(f"{name:<{width}} {cells}")
    overall = summary.get("overall", {})
    if "entropy_pooled" in overall:
        lines.append(f"all grasps pooled: entropy {overall['entropy_pooled']:.3f} ({MAX_ENTROPY}), "
                     f"cluster size {overall['cluster_size_pooled']:.3f} cm")
    if "pair_entropy_pooled" in overall:
        lines.append(f"all two-hand pairs pooled: entropy {overall['pair_entropy_pooled']:.3f} ({MAX_ENTROPY}), "
                     f"cluster size {overall['pair_cluster_size_pooled']:.3f} cm")
    return "\n".join(lines)


# Literature figures (ContactGen on GRAB, from the paper) beside which our figures are printed.
PAPER = {"penetration_volume": 2.72, "contact": 0.96, "simulation_displacement": 2.16,
         "entropy_pooled": 2.88, "cluster_size_pooled": 4.11}


def markdown_table(summary: dict[str, dict[str, float]], reference: dict[str, dict[str, float]] | None = None,
                   reference_name: str = "reference") -> list[str]:
    """The overall figures as a Markdown table beside the paper's (and, optionally, a
    second summary's), then one row per object."""
    o = summary["overall"]
    rows = [("penetration volume (cm³, mean)", "penetration_volume"), ("contact ratio", "contact"),
            ("contact ratio within 2 mm", "contact_2mm"),
            ("simulation displacement 0.15 s (cm, mean)", "simulation_displacement"),
            ("simulation displacement 1 s (cm, mean)", "simulation_displacement_1s"),
            ("thumb opposes a finger (share of grasps)", "thumb_opposition"),
            ("fingers in contact (of 4, mean)", "fingers_in_contact"),
            ("palm in contact (share)", "palm_contact"),
            ("resting on an open palm (share)", "open_palm"),
            ("held in all six directions, 1 s (share)", "held_all_six"),
            ("held in at least three directions (share)", "held_three"),
            ("held along down (share)", "held_down"),
            ("right hand: penetration volume (cm³, mean)", "penetration_volume_right"),
            ("left hand: penetration volume (cm³, mean)", "penetration_volume_left"),
            ("right hand: contact ratio within 2 mm", "contact_right"),
            ("left hand: contact ratio within 2 mm", "contact_left"),
            ("hand-hand shared volume (cm³, mean)", "hand_hand_volume"),
            ("hand-hand deepest penetration (mm, mean)", "hand_hand_depth"),
            ("hand-hand deepest within 2 mm (share of pairs)", "hand_hand_depth_2mm"),
            (f"entropy, all grasps pooled ({MAX_ENTROPY})", "entropy_pooled"),
            ("cluster size, all grasps pooled (cm)", "cluster_size_pooled"),
            (f"entropy, all two-hand pairs pooled ({MAX_ENTROPY})", "pair_entropy_pooled"),
            ("cluster size, all two-hand pairs pooled (cm)", "pair_cluster_size_pooled")]
    head = "| metric | value |" + (f" {reference_name} |" if reference else "") + " ContactGen paper |"
    lines = [head, "|---|---:|" + ("---:|" if reference else "") + "---:|"]
    for label, key in rows:
        if key not in o:
            continue
        cells = [_cell(o[key])]
        if reference:   # a figure the reference was not measured for reads "-"
            cells.append(_cell(reference["overall"].get(key, float("nan"))))
        cells.append(f"{PAPER[key]:.2f}" if key in PAPER else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    short = {"penetration_volume": "pen. cm³", "contact": "contact", "contact_2mm": "contact 2 mm",
             "simulation_displacement": "sim. cm", "simulation_displacement_1s": "sim. 1 s cm",
             "entropy": "entropy", "cluster_size": "cluster cm"}
    keys = [k for k in short if any(k in row for name, row in summary.items() if name != "overall")]
    lines += ["", "| object | " + " | ".join(short[k] for k in keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, row in summary.items():
        if name != "overall":
            lines.append(f"| {name} | " + " | ".join(_cell(row.get(k, float("nan"))) for k in keys) + " |")
    return lines


def _cell(value: float) -> str:
    """A table figure to two decimals; one not measured (NaN) reads "-"."""
    return "-" if np.isnan(value) else f"{value:.2f}"
