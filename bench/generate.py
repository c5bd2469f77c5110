"""Benchmark: `cgen-tool generate` end to end on the demo's mug, 20 grasps vs 1, same run.

    python bench/generate.py [--samples 20] [--preset balanced] [--candidates 2] [--threads N] [--out DIR]

Runs what ``cgen-tool generate mug.obj -n 20 --preset balanced`` runs, through the
library: load (object file, shipped model, hand and solver), sample maps (surface points and
CVAE), solve (contact solver, every candidate), select (the object's convex decomposition, the
hold test's stand-in and the contact terms of each candidate, the -y drop of the kept ones,
:mod:`cgen_tool.generation.selection`; a second round of candidates, where one is needed, adds to
the solve and select), write (USD stage, meshes,
parameters, previews). The object is the bundled mug the demo generates on, written once as an
OBJ so that loading goes through the same reader as a user's asset. The first run is
cold, like a fresh CLI process; a 1-grasp run after it is the reference. Prints wall
and CPU seconds per stage (CPU time shows the cost when other jobs share the cores),
the ratio to the 30 s target, and peak resident memory.
"""

from __future__ import annotations

import time

_START = time.perf_counter()   # before the heavy imports: the CLI pays for them too

import argparse
import os
import resource
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
import trimesh

from cgen_tool.generation import pipeline as generation
from cgen_tool.generation import selection
from cgen_tool.objects.loading import load_object
from cgen_tool.generation.pipeline import GenerateRequest, Generator
from cgen_tool.objects.library import build_object, library
from cgen_tool.app.operators.demo import DEMO_OBJECT
from cgen_tool.results.folder import ExportOptions, write_object_results

TARGET_S = 30.0
STAGES = ("load", "sample maps", "solve", "select", "write")
# What the selection measures, round by round (CandidatePool) and of the kept grasps: its time.
SELECTION_MEASURES = ("contact_scores", "stand_in_tests", "drop_scores", "score_grasp_types")


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mib() -> float:
    """Resident memory now, to show what the run adds on top of the imports."""
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * resource.getpagesize() / 2**20


def clock() -> tuple[float, float]:
    """(wall, CPU) seconds now. CPU time (all threads, and the worker processes that have
    finished: the selection's drop tests) says what a stage costs even when other jobs
    share the cores and stretch the wall time."""
    t = os.times()
    return time.perf_counter(), t.user + t.system + t.children_user + t.children_system


@dataclass
class Run:
    """Wall and CPU seconds per stage of one pipeline run, and the peak memory after each stage."""

    wall: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    peak_mib: dict[str, float] = field(default_factory=dict)
    solved: list[int] = field(default_factory=list)   # candidates solved, per round

    def add(self, stage: str, start: tuple[float, float], end: tuple[float, float]) -> None:
        self.wall[stage] = self.wall.get(stage, 0.0) + end[0] - start[0]
        self.cpu[stage] = self.cpu.get(stage, 0.0) + end[1] - start[1]
        self.peak_mib[stage] = peak_rss_mib()

    @property
    def total(self) -> float:
        return sum(self.wall.values())

    @property
    def total_cpu(self) -> float:
        return sum(self.cpu.values())


def pipeline(asset: Path, out_dir: Path, samples: int, preset: str, candidates: float) -> Run:
    """One `generate` run, timed per stage; the solve and the selection's measures are wrapped so
    that solving and selecting, all inside one :class:`Generator` call, are told apart without
    copying it, and the rest of the call counts as sampling."""
    run = Run()
    t = clock()
    loaded = load_object(asset)
    generate = Generator.load()
    loaded_at = clock()
    run.add("load", t, loaded_at)

    solve_split = generation.solve_split
    measures = {name: getattr(selection, name) for name in SELECTION_MEASURES}

    def timed(function, stage):
        def call(*args, **kwargs):
            begin = clock()
            try:
                return function(*args, **kwargs)
            finally:
                run.add(stage, begin, clock())
        return call

    def counted_solve(solver, maps, *args, **kwargs):
        run.solved.append(len(maps))
        return solve_split(solver, maps, *args, **kwargs)

    generation.solve_split = timed(counted_solve, "solve")
    for name, measure in measures.items():
        setattr(selection, name, timed(measure, "select"))
    decompose = selection.physics.DropTest   # the object's convex decomposition, made once for the selection
    selection.physics.DropTest = timed(decompose, "select")
    request = GenerateRequest(samples=samples, side="right", seed=0, preset=preset, candidates=candidates)
    try:
        grasps = generate(loaded.mesh, request)
    finally:
        generation.solve_split = solve_split
        selection.physics.DropTest = decompose
        for name, measure in measures.items():
            setattr(selection, name, measure)
    # The rest of the call, every round's: surface points, the object's SDF, the CVAE's maps.
    generated = clock()
    run.wall["sample maps"] = generated[0] - loaded_at[0] - run.wall["solve"] - run.wall.get("select", 0.0)
    run.cpu["sample maps"] = generated[1] - loaded_at[1] - run.cpu["solve"] - run.cpu.get("select", 0.0)
    run.peak_mib["sample maps"] = peak_rss_mib()
    t = clock()
    write_object_results(out_dir, asset.stem, loaded.mesh, grasps, generate.hand_for, ExportOptions())
    run.add("write", t, clock())
    assert len(grasps) == samples
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--candidates", type=float, default=GenerateRequest.candidates,
                        help="candidates solved per grasp kept [default: the tool's]")
    parser.add_argument("--out", type=Path, help="Keep the results here [default: a temporary folder].")
    parser.add_argument("--threads", type=int, help="torch threads [default: torch's, one per core].")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    imports = time.perf_counter() - _START
    after_imports = current_rss_mib()

    with tempfile.TemporaryDirectory(prefix="bench_generate_") as temp:
        root = args.out or Path(temp)
        root.mkdir(parents=True, exist_ok=True)
        spec = next(s for s in library("val") if s.name == DEMO_OBJECT)
        mug = build_object(spec)
        asset = root / "mug.obj"
        trimesh.Trimesh(mug.vertices, mug.faces, process=False).export(asset)
        runs = {args.samples: pipeline(asset, root / f"n{args.samples}", args.samples, args.preset, args.candidates),
                1: pipeline(asset, root / "n1", 1, args.preset, args.candidates)}

    print(f"threads {torch.get_num_threads()}, preset {args.preset}, {args.candidates:g} candidates a grasp, "
          f"object {DEMO_OBJECT} "
          f"({len(mug.faces)} faces), imports {imports:.2f} s, load average {os.getloadavg()[0]:.1f}")
    big, one = runs[args.samples], runs[1]
    print(f"{'stage':<12} {f'{args.samples} grasps (cold)':>18} {'(CPU)':>9} {'1 grasp (warm)':>16} {'(CPU)':>9} "
          f"{'peak RSS':>10}")
    for stage in STAGES:
        print(f"{stage:<12} {big.wall[stage]:16.2f} s {big.cpu[stage]:7.2f} s {one.wall[stage]:14.2f} s "
              f"{one.cpu[stage]:7.2f} s {big.peak_mib[stage]:6.0f} MiB")
    print(f"{'total':<12} {big.total:16.2f} s {big.total_cpu:7.2f} s {one.total:14.2f} s {one.total_cpu:7.2f} s")
    print(f"candidates solved: {' + '.join(map(str, big.solved))} for {args.samples} grasps "
          f"({len(big.solved)} round{'s' if len(big.solved) > 1 else ''})")
    print(f"{args.samples} grasps / {TARGET_S:.0f} s target = {big.total / TARGET_S:.2f} "
          f"(with imports {(big.total + imports) / TARGET_S:.2f})")
    print(f"per grasp {big.total / args.samples:.2f} s = {big.total / args.samples / one.total:.2f} x one grasp "
          f"alone ({one.total:.2f} s, measured in this run after the first, so warm)")
    print(f"memory: {after_imports:.0f} MiB resident after imports, peak {peak_rss_mib():.0f} MiB (ru_maxrss)")

if __name__ == "__main__":
    main()
