"""Benchmark: which hold score should the selection keep the candidates by?

    python bench/hold_selection.py [--objects 8 | --held-out] [--candidates 60] [--keep 20] [--work data/hold_selection]

For the first object of each of the first ``--objects`` validation families (or, with
``--held-out``, for :data:`HELD_OUT`: eleven objects no weight was chosen on),
``--candidates`` grasps are sampled and solved as ``generate`` solves them (every one kept),
then each is measured once: the full six-direction hold test
(:func:`cgen_tool.measure.physics.hold_test`), the object dropped afresh along each of the six
directions for 12, 24 and 35 steps into the hand as one body (the drop test's) and as the hold
test's one body per part, and the penetration volume. Candidates and measurements are stored
under ``--work``, so a rerun only re-chooses.

Then ``--keep`` per object are chosen with the shipped greedy spread
(:func:`cgen_tool.generation.selection.spread_choice`) by each score: the -y drop alone, the
-y drop with the charge for a thumb that opposes no finger
(:data:`~cgen_tool.generation.selection.NO_OPPOSITION_CM`: the score before the two stages),
that less a bonus for the contact wrenches' quality
(:func:`cgen_tool.measure.metrics.wrench_quality`), the six drops' mean displacement, alone and
with the same charge and bonus, two stages (the six drops on the :data:`SHORTLIST_PER_KEPT` times
``--keep`` best by the -y drop: the selection before the stand-in), the shipped stand-in on every
candidate (the hold test with each part its convex hull,
:func:`~cgen_tool.generation.selection.hull_hold_cm`, as
:func:`~cgen_tool.generation.selection.keep_holding` chooses), and the full test itself
(an oracle: the best any ranking of these candidates could do). It prints, for each, the kept
grasps' share held in all six directions, in at least three and along down, with thumb
opposition, their penetration and pooled entropy (the mean over :data:`ENTROPY_SEEDS` K-means seeds: one seed's moves by 0.05
with the objects' order alone), and the area under the ROC curve of the score over all
candidates; then the pool's own hold rate and the seconds each measure takes a candidate.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hold_predictor import auc

from cgen_tool.contact.solver import ContactSolver
from cgen_tool.core.forking import forked_map
from cgen_tool.generation import selection
from cgen_tool.generation.pipeline import GenerateRequest, generate_grasps, load_generator
from cgen_tool.hand.model import HandModel, hands_by_side, right_hand_keypoints
from cgen_tool.measure import metrics, physics
from cgen_tool.objects.library import build_object, library
from cgen_tool.synth import store as dataset

ROOT = Path(__file__).resolve().parents[1]
GRAVITIES = list(physics.HOLD_GRAVITIES.values())   # -y first
STEPS = (12, 24, 35)
# The two-stage selection before the stand-in: the best 1.5 times as many as were kept by the -y
# drop ranked again by the six drops.
SHORTLIST_PER_KEPT = 1.5
ENTROPY_SEEDS = 12
# Objects no weight of the selection was chosen on: pybullet's duck and one object of each of
# ten families other than its first (the first ones are the default set).
HELD_OUT = ("pybullet/duck", "box/100001", "cylinder/100001", "sphere/100001", "cone/100001", "capsule/100001",
            "torus/100001", "bottle/100001", "revolved/100001", "mug/100002", "tool/100001")


def measure(drop: physics.DropTest, hand: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict:
    """One candidate's full hold test and short drops, with the seconds each took (the
    per-part drops also once stopped at the hold limit, as a selection would run them)."""
    vertices, faces, parts = hand
    started = time.perf_counter()
    held = physics.hold_test(drop, vertices, faces, parts)
    full = time.perf_counter()
    runs = drop.displacements(vertices, faces, GRAVITIES, STEPS)
    short = time.perf_counter()
    runs_parts = drop.displacements(vertices, faces, GRAVITIES, STEPS, hand_parts=parts,
                                    contact_erp=physics.HOLD_CONTACT_ERP)
    parts_done = time.perf_counter()
    drop.displacements(vertices, faces, GRAVITIES, STEPS, stop_above=physics.HOLD_LIMIT_CM, hand_parts=parts,
                       contact_erp=physics.HOLD_CONTACT_ERP)
    return {"directions": held.directions_held, "down": float(held.held_down), "runs": runs,
            "runs_parts": runs_parts, "t_full": full - started, "t_six": short - full,
            "t_parts": parts_done - short, "t_parts_stopped": time.perf_counter() - parts_done,
            **measure_stand_in(drop, hand)}


def measure_stand_in(drop: physics.DropTest, hand: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict:
    """The selection's stand-in for the hold test (each part its convex hull): how far the
    object moved along each direction (cm), and the seconds it took."""
    started = time.perf_counter()
    test = physics.hold_test(drop, *hand, stand_in=True)
    return {"stand_in": test.displacement_cm, "t_stand_in": time.perf_counter() - started}


def candidates_of(spec, work: Path, model, solver, count: int, hand_for) -> tuple[list, list[dict]]:
    """The object's solved candidates and their measurements, from ``work`` when stored."""
    obj = build_object(spec)
    path = work / dataset.file_name(spec.name)
    stored = dataset.read_grasp_arrays(path)
    if stored is None:
        grasps = generate_grasps(obj, model(), solver, GenerateRequest(samples=count, candidates=1.0, seed=0))
        dataset.write_grasp_arrays(path, grasps)
    else:
        grasps = stored[0]
    measured = path.with_suffix(".holds.json")   # the hold test's hand one body per part
    hands = [(hand_for(g.side).skin_grasp(g).vertices[0].numpy().astype(np.float64), hand_for(g.side).faces.numpy(),
              hand_for(g.side).part_labels.numpy()) for g in grasps]
    if measured.exists():
        rows = json.loads(measured.read_text())
        if all("stand_in" in row for row in rows):
            return grasps, rows
        with physics.DropTest(obj.vertices, obj.faces) as drop:   # stored before the stand-in
            for row, added in zip(rows, forked_map(measure_stand_in, hands, drop)):
                row.update(added)
    else:
        with physics.DropTest(obj.vertices, obj.faces) as drop:
            rows = forked_map(measure, hands, drop)
        for row, (v, f, _) in zip(rows, hands):
            row["penetration"] = metrics.penetration_volume(v, f, obj.vertices, obj.faces,
                                                            voxel=selection.RANKING_VOXEL_M)
    measured.write_text(json.dumps(rows))
    return grasps, rows


def add_grasp_types(obj, rows: list[dict], posed: list, hand: HandModel) -> None:
    """Each candidate's thumb opposition and contact wrench quality (in the selection's frame,
    :func:`cgen_tool.measure.metrics.wrench_frame`) into its row: cheap, so measured on every run."""
    labels = hand.part_labels.numpy()
    centre, reach = metrics.wrench_frame(obj.vertices)
    for row, pose in zip(rows, posed):
        vertices = pose.vertices[0].numpy()
        contacts = metrics.digit_contacts(vertices, labels, obj.vertices, obj.faces)
        kind = metrics.grasp_type(vertices, labels, pose.keypoints[0].numpy(), obj.vertices, obj.faces, contacts)
        row["opposed"] = float(kind.thumb_opposition)
        row["wrench"] = metrics.wrench_quality(contacts, centre, reach)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=8, help="validation families, the first object of each")
    parser.add_argument("--held-out", action="store_true", help="the eleven objects of HELD_OUT instead")
    parser.add_argument("--candidates", type=int, default=60, help="solved per object [60: as 20 grasps solve]")
    parser.add_argument("--keep", type=int, default=20)
    parser.add_argument("--work", type=Path, default=ROOT / "data" / "hold_selection")
    args = parser.parse_args()
    torch.set_num_threads(2)
    args.work.mkdir(parents=True, exist_ok=True)

    firsts: dict[str, object] = {}
    for spec in library("val"):
        firsts.setdefault(spec.name.split("/")[0], spec)
    specs = list(firsts.values())[:args.objects]
    if args.held_out:
        specs = [s for s in library("val") if s.name in HELD_OUT]
    hand = HandModel.builtin("right")
    hand_for = hands_by_side(hand)
    solver = ContactSolver(hand)
    model = functools.cache(load_generator)      # loaded only when a candidate set is not stored

    objects = []
    for spec in specs:
        grasps, rows = candidates_of(spec, args.work, model, solver, args.candidates, hand_for)
        posed = [hand_for(g.side).skin_grasp(g) for g in grasps]
        add_grasp_types(build_object(spec), rows, posed, hand)
        keypoints = np.stack([right_hand_keypoints(p, g.side) for g, p in zip(grasps, posed)])
        objects.append((rows, selection.pose_features(grasps, posed), keypoints))
        print(f"{spec.name}: {np.mean([r['directions'] == 6 for r in rows]):.0%} of the candidates held in all six",
              flush=True)

    def six(key: str, step: int) -> Callable[[dict], float]:
        return lambda r: float(np.mean([run[STEPS.index(step)] for run in r[key]]))

    def stand_in(r: dict) -> float:
        return selection.hull_hold_cm(physics.HoldTest(r["stand_in"]))

    def drop_y(r: dict) -> float:
        return r["runs"][0][STEPS.index(35)]

    def charged(drop: Callable[[dict], float], wrench: bool = True) -> Callable[[dict], float]:
        bonus = selection.WRENCH_BONUS_CM if wrench else 0.0
        return lambda r: drop(r) + selection.NO_OPPOSITION_CM * (1.0 - r["opposed"]) - bonus * r["wrench"]

    # Each row: the score, and the score that ranks the shortlist again (None: one stage).
    drops: dict[str, tuple[Callable[[dict], float], Callable[[dict], float] | None]] = {
        "-y drop 35": (drop_y, None),
        "-y drop 35 + opposition (before)": (charged(drop_y, wrench=False), None),
        f"... - {selection.WRENCH_BONUS_CM:g} x wrench quality": (charged(drop_y), None),
        **{f"six drops {n}": (six("runs", n), None) for n in STEPS},
        "six drops 35, per part": (six("runs_parts", 35), None),
        "six drops 35 + opposition - wrench": (charged(six("runs", 35)), None),
        "two stages, six drops 35 (before)": (charged(drop_y), charged(six("runs", 35))),
        "stand-in, every candidate (shipped)": (charged(stand_in), None),
        "full test (oracle)": (lambda r: -float(r["directions"]), None),
    }
    every = [r for rows, _, _ in objects for r in rows]
    held = np.array([r["directions"] for r in every])
    print(f"\n{'hold score':<36} {'AUC six':>8} {'kept: six':>10} {'>= 3':>6} {'down':>6} {'opposed':>8} "
          f"{'pen cm3':>8} {'entropy':>8}")
    for name, (drop, again) in drops.items():
        score = lambda r: drop(r) + selection.PENETRATION_WEIGHT_CM * r["penetration"]  # noqa: E731
        kept, kept_keypoints = [], []
        for rows, features, keypoints in objects:
            order = np.argsort([score(r) for r in rows], kind="stable")
            if again is not None:   # as keep_holding: the shortlist ranked again
                order = order[:round(SHORTLIST_PER_KEPT * args.keep)]
            final = again or drop
            ranked = [final(rows[i]) + selection.PENETRATION_WEIGHT_CM * rows[i]["penetration"] for i in order]
            chosen = order[selection.spread_choice(np.array(ranked), features[order], args.keep,
                                                   selection.SPREAD_WEIGHT_PER_CM)]
            kept += [rows[i] for i in chosen]
            kept_keypoints.append(keypoints[chosen])
        directions = np.array([r["directions"] for r in kept])
        pooled = np.concatenate(kept_keypoints)
        entropy = np.mean([metrics.diversity(pooled, seed=k)[0] for k in range(ENTROPY_SEEDS)])
        area = auc(-np.array([score(r) for r in every]), held == 6)
        print(f"{name:<36} {area:>8.3f} {np.mean(directions == 6):>10.1%} {np.mean(directions >= 3):>6.1%} "
              f"{np.mean([r['down'] for r in kept]):>6.1%} {np.mean([r['opposed'] for r in kept]):>8.1%} "
              f"{np.mean([r['penetration'] for r in kept]):>8.2f} {entropy:>8.3f}")
    print(f"\n{len(every)} candidates: {np.mean(held == 6):.1%} held in all six; seconds a candidate: full test "
          f"{np.mean([r['t_full'] for r in every]):.2f}, six drops to 35 steps {np.mean([r['t_six'] for r in every]):.2f}, "
          f"per part {np.mean([r['t_parts'] for r in every]):.2f}, "
          f"stopped at {physics.HOLD_LIMIT_CM:g} cm {np.mean([r['t_parts_stopped'] for r in every]):.2f}, "
          f"the stand-in {np.mean([r['t_stand_in'] for r in every]):.2f}")


if __name__ == "__main__":
    main()
