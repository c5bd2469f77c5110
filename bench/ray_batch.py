"""Benchmark: the same batch on the local pool and on Ray, with 1 and 2 worker CPUs, same run.

    python bench/ray_batch.py [--objects 6] [--samples 4] [--address HOST:PORT]

The batch generates ``--samples`` grasps (fast solver, no extra candidates, no previews)
on each of ``--objects`` library objects written as OBJ files, as ``cgen-tool batch``
does. Each configuration is one cold run, as a user's command is: its wall time includes
starting the workers (and, for Ray, the runtime). Printed per configuration: wall seconds,
objects an hour, and the ratio to the local pool of the same size. Then the driver's
time per task, from 400 tasks that do nothing, against the local pool's: what the driver
and Ray add to every object, whatever its work, and so the most tasks an hour one driver
can hand out. Without ``--address`` Ray runs a private
runtime of the configuration's CPUs on this machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import trimesh


def _nothing(task: int) -> int:
    return task


class Stopwatch:
    """A progress bar that notes when each object finishes."""

    def __init__(self, **_: object) -> None:
        self.times: list[float] = []

    def update(self, n: int = 1) -> None:
        self.times.append(time.perf_counter())

    def set_postfix_str(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


def batch_seconds(inputs: Path, out: Path, workers: int, executor, samples: int) -> tuple[float, float]:
    """(wall seconds of the cold run, seconds between objects once the workers run)."""
    from cgen_tool.app.batch import GenerateSource, run_batch
    from cgen_tool.generation.pipeline import GenerateRequest
    from cgen_tool.results.folder import ExportOptions

    source = GenerateSource(GenerateRequest(samples=samples, preset="fast", candidates=1.0))
    watch = Stopwatch()
    started = time.perf_counter()
    summary = run_batch(inputs, out, source, ExportOptions(previews=False), workers=workers, executor=executor,
                        progress=lambda **_: watch)
    assert summary.failed == 0 and summary.done > 0, summary
    steady = (watch.times[-1] - watch.times[0]) / max(1, len(watch.times) - 1)
    return time.perf_counter() - started, steady


def per_task_overhead_s(executor, tasks: int = 400) -> float:
    """The driver's seconds per task, whatever starting the workers costs: empty tasks, timed
    from the first outcome to the last."""
    times = [time.perf_counter() for _ in executor.map_unordered(_nothing, list(range(tasks)))]
    return (times[-1] - times[0]) / (tasks - 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--address", default=None, help="a running Ray cluster instead of a private runtime")
    args = parser.parse_args()

    from cgen_tool.core.executor import ExecutorChoice, LocalPool
    from cgen_tool.core.ray_pool import RayPool
    from cgen_tool.objects.library import build_object, library

    root = Path(tempfile.mkdtemp(prefix="cgen-bench-ray-"))
    inputs = root / "in"
    inputs.mkdir()
    for entry in library("val")[: args.objects]:
        mesh = build_object(entry)
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(inputs / f"{entry.name.replace('/', '_')}.obj")

    rows = []
    for cpus in (1, 2):
        local = batch_seconds(inputs, root / f"local{cpus}", cpus, ExecutorChoice("local"), args.samples)
        ray = batch_seconds(inputs, root / f"ray{cpus}", cpus, ExecutorChoice("ray", args.address), args.samples)
        rows.append((cpus, local, ray))
    print(f"batch of {args.objects} objects, {args.samples} grasps each (fast solver), one cold run each; "
          "'steady' is the time between finished objects once the workers run:")
    print(f"{'CPUs':>4} {'local s':>8} {'steady s':>8} {'ray s':>7} {'steady s':>8} {'ray/local':>9} "
          f"{'steady ray/local':>16} {'ray obj/h':>9}")
    for cpus, (local, local_steady), (ray, ray_steady) in rows:
        print(f"{cpus:>4} {local:8.1f} {local_steady:8.2f} {ray:7.1f} {ray_steady:8.2f} {ray / local:9.2f} "
              f"{ray_steady / local_steady:16.2f} {3600 / ray_steady:9.0f}")

    local_task = per_task_overhead_s(LocalPool(2, threads=1))
    ray_pool = RayPool(2, address=args.address, cpus=2)
    try:
        ray_task = per_task_overhead_s(ray_pool)
    finally:
        ray_pool.close()
    print(f"driver time per task (400 empty tasks, 2 workers): local pool {local_task * 1000:.2f} ms, "
          f"Ray {ray_task * 1000:.2f} ms, ratio {ray_task / local_task:.2f}")


if __name__ == "__main__":
    main()
