"""Benchmark: which 20 of the solved candidates (60, as the tool solves) should generation keep?

    python bench/selection.py VAL_DATASET [--side right | two] [--model model/contactgen_cpu.pt] \
        [--objects 10 | --per-family 2] [--weights 0.1 0.3 1.0] [--penetration-weights 0.6] [--solved 60] \
        [--pools 40] [--seeds 0 1 2] [--work data/selection_bench] [--workers 1] [--per-object]

VAL_DATASET is a synthesis folder on validation objects (``cgen-tool synth --objects
val``). For each of its first ``--objects`` objects (or the first ``--per-family`` of
each family, the name before ``/``: the first ten alone are easier than the rest,
so a choice tuned on them does worse on the whole set), ``--solved`` candidates are
sampled and solved once (``cgen-tool generate``'s pipeline with every candidate kept;
stored under ``--work``, so a rerun only re-selects). Then 20 are chosen in several ways and each
choice is measured with :mod:`cgen_tool.evaluation.report`:

- ``first 20``: the model's raw samples, no choice;
- ``hold``: the best holding (``spread_weight`` 0);
- ``spread w``: the greedy hold-and-spread choice with ``spread_weight`` w
  (:data:`cgen_tool.generation.selection.SPREAD_WEIGHT_PER_CM` is the shipped one);
- ``spread w of n``: the same from the first n candidates only, for each n in
  ``--pools`` below ``--solved``: what solving fewer candidates (``--candidates n/20``)
  would keep;
- ``spread w pen p``: the same with each ``--penetration-weights`` p in place of
  :data:`cgen_tool.generation.selection.PENETRATION_WEIGHT_CM`, when more than one is given;
- ``synthesised``: the same objects' training-engine grasps, the reference.

It prints one row per choice: penetration volume, contact ratio, simulation
displacement and the pooled entropy and cluster size, the figures the issue's targets
are set in. With several ``--seeds`` the candidates are sampled and solved once for each
seed, and a row gives each figure's mean over the seeds and the range of the entropy,
which moves by a few hundredths from one set of candidates to the next.

With ``--side two``, VAL_DATASET is a two-hand synthesis folder (``synth --hands two
--objects two_val``) and the candidates are two-hand pairs, kept by
:func:`cgen_tool.generation.selection.keep_holding_pairs`' scores and spread
(:data:`cgen_tool.generation.selection.PAIR_SPREAD_WEIGHT_PER_CM` is the shipped weight);
the figures are the pairs' (both hands' penetration and contact averaged, the pair's
drop test, the pooled pair entropy and cluster size).
"""

from __future__ import annotations

import argparse
import collections
import itertools
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cgen_tool.synth import store as dataset
from cgen_tool.evaluation import report as evaluation
from cgen_tool.generation import selection
from cgen_tool.generation.pipeline import GenerateRequest, default_model_path, generate_grasps, load_generator
from cgen_tool.core.types import Grasp
from cgen_tool.hand.model import HandModel, hands_by_side
from cgen_tool.core.paths import cache_dir
from cgen_tool.contact.solver import ContactSolver

KEEP = 20
CANDIDATES = round(KEEP * GenerateRequest.candidates)   # as many as the tool solves for 20


def solved_candidates(mesh, work: Path, name: str, model, solver, count: int, side: str, seed: int) -> list[Grasp]:
    """``count`` candidates (one-hand grasps, or two-hand pairs' hands in turn) as generation
    solves them, all kept; stored under ``work``, so a rerun only re-selects."""
    path = work / dataset.file_name(f"{name}-{side}-seed{seed}")
    stored = dataset.read_grasp_arrays(path)
    per_candidate = 2 if side == "two" else 1
    if stored is not None and len(stored[0]) == per_candidate * count:
        return stored[0]
    started = time.perf_counter()
    grasps = generate_grasps(mesh, model, solver, GenerateRequest(samples=count, candidates=1.0, seed=seed, side=side))
    dataset.write_grasp_arrays(path, grasps)
    print(f"{name} (seed {seed}): {len(grasps) // per_candidate} candidates solved in "
          f"{time.perf_counter() - started:.1f} s", flush=True)
    return grasps


def measured_pool(mesh, grasps: list[Grasp], side: str, penetration_weights: list[float], hand_for
                  ) -> tuple[list[list[Grasp]], dict[float, np.ndarray], np.ndarray]:
    """The candidates (each a list of its grasps: one hand or a pair), their hold scores for
    each penetration weight (one hand) and the features their spread is measured on."""
    if side == "two":
        pairs = evaluation.two_hand_pairs(grasps)
        posed = [tuple(hand_for(g.side).skin_grasp(g) for g in pair) for pair in pairs]
        scores = selection.pair_hold_scores(mesh, pairs, posed, hand_for)
        return [list(p) for p in pairs], {penetration_weights[0]: scores}, selection.pair_spread_features(posed)
    posed = [hand_for(g.side).skin_grasp(g) for g in grasps]
    selection.hold_scores(mesh, grasps, posed, hand_for)
    scores = {p: selection.weighed_hold(grasps, p) for p in penetration_weights}
    return [[g] for g in grasps], scores, selection.pose_features(grasps, posed)


def chosen_objects(items: Iterable[tuple[str, Any, Any]], objects: int, per_family: int | None) -> Iterator:
    """The first ``objects`` items, or the first ``per_family`` of every family."""
    if per_family is None:
        yield from itertools.islice(items, objects)
        return
    taken: collections.Counter[str] = collections.Counter()
    for item in items:
        family = item[0].split("/")[0]
        if taken[family] < per_family:
            taken[family] += 1
            yield item


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("validation", type=Path)
    parser.add_argument("--side", choices=("right", "two"), default="right",
                        help="one-hand grasps or two-hand pairs [right]")
    parser.add_argument("--model", type=Path, help="[default: the shipped model for --side]")
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--per-family", type=int, help="the first N objects of every family instead")
    parser.add_argument("--weights", type=float, nargs="*", default=[0.1, 0.3, 1.0])
    parser.add_argument("--penetration-weights", type=float, nargs="*", default=[selection.PENETRATION_WEIGHT_CM],
                        help="cm of displacement a cm³ of penetration costs in the hold score (one hand)")
    parser.add_argument("--solved", type=int, default=CANDIDATES, help="candidates solved per object [default: as the tool]")
    parser.add_argument("--pools", type=int, nargs="*",
                        help="candidates chosen from (the first n of those solved) [default: all]")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0], help="candidate sets, each sampled with its seed [0]")
    parser.add_argument("--work", type=Path, default=Path("data/selection_bench"))
    parser.add_argument("--workers", type=int, default=1, help="objects measured at once")
    parser.add_argument("--per-object", action="store_true", help="also each object's displacement per choice")
    args = parser.parse_args()
    two = args.side == "two"
    if two and len(args.penetration_weights) > 1:
        parser.error("--penetration-weights compares one-hand scores; pairs have one")
    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)

    model, hand = load_generator(args.model or default_model_path(args.side)), HandModel.builtin("right")
    solver, hand_for = ContactSolver(hand), hands_by_side(hand)
    references = (((name, mesh, [g for pair in pairs for g in pair]) for name, mesh, pairs
                   in dataset.object_pairs(args.validation, KEEP)) if two
                  else dataset.object_grasps(args.validation, KEEP))
    pools = []
    for name, mesh, reference in chosen_objects(references, args.objects, args.per_family):
        for seed in args.seeds:
            grasps = solved_candidates(mesh, args.work, name, model, solver, args.solved, args.side, seed)
            pools.append((name, seed, mesh, *measured_pool(mesh, grasps, args.side, args.penetration_weights,
                                                           hand_for), reference))

    first_p = args.penetration_weights[0]
    choices = {"first 20": lambda scores, features: np.arange(KEEP),
               "hold": lambda scores, features: selection.spread_choice(scores[first_p], features, KEEP, 0.0)}
    for p, n, w in itertools.product(args.penetration_weights, sorted(args.pools or [args.solved], reverse=True),
                                     args.weights):
        label = (f"spread {w:g}" + (f" of {n}" if n < args.solved else "")
                 + (f" pen {p:g}" if len(args.penetration_weights) > 1 else ""))
        choices[label] = lambda scores, features, w=w, n=n, p=p: selection.spread_choice(scores[p][:n], features[:n],
                                                                                          KEEP, w)
    rows = {label: {seed: [(name, mesh, [g for i in np.sort(pick(scores, features)) for g in candidates[i]])
                           for name, s, mesh, candidates, scores, features, _ in pools if s == seed]
                    for seed in args.seeds} for label, pick in choices.items()}
    rows["synthesised"] = {args.seeds[0]: [(name, mesh, reference) for name, s, mesh, _, _, _, reference in pools
                                           if s == args.seeds[0]]}

    def figures_of(o: dict[str, float]) -> list[float]:
        """Penetration, contact, drop, pooled entropy and cluster size; a pair's both hands averaged."""
        if two:
            return [(o["penetration_volume_right"] + o["penetration_volume_left"]) / 2,
                    (o["contact_right"] + o["contact_left"]) / 2, o["simulation_displacement"],
                    o["pair_entropy_pooled"], o["pair_cluster_size_pooled"]]
        return [o[k] for k in ("penetration_volume", "contact", "simulation_displacement", "entropy_pooled",
                               "cluster_size_pooled")]

    print(f"{'choice':>18} {'pen cm³':>8} {'contact':>8} {'sim cm':>7} {'entropy':>8} {'range':>13} {'cluster cm':>11}")
    displacements = {}
    for label, by_seed in rows.items():
        figures, per_object = [], collections.defaultdict(list)
        for items in by_seed.values():
            summary = evaluation.evaluate_objects(items, workers=args.workers, cache=cache_dir() / "evaluation")
            figures.append(figures_of(summary["overall"]))
            for name, _, _ in items:   # an object with no grasps has no figure
                per_object[name].append(summary.get(name, {}).get("simulation_displacement", np.nan))
        pen, contact, sim, entropy, cluster = np.mean(figures, axis=0)
        low, high = min(f[3] for f in figures), max(f[3] for f in figures)
        print(f"{label:>18} {pen:8.2f} {contact:8.3f} {sim:7.2f} {entropy:8.3f} {f'{low:.3f}-{high:.3f}':>13} "
              f"{cluster:11.2f}", flush=True)
        displacements[label] = {name: float(np.mean(d)) for name, d in per_object.items()}
    if args.per_object:
        print("\nsimulation displacement (cm) per object" + (", mean over the seeds" if len(args.seeds) > 1 else ""))
        print(f"{'object':>22} " + " ".join(f"{label:>18}" for label in displacements))
        for name in dict.fromkeys(name for name, *_ in pools):
            print(f"{name:>22} " + " ".join(f"{d[name]:18.2f}" for d in displacements.values()))


if __name__ == "__main__":
    main()
