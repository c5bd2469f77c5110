"""Batch export: every asset in a folder -> one results folder per object and a manifest.

Objects are independent jobs, run in a process pool. Each job writes its results folder
atomically (see :mod:`cgen_tool.results`); the main process records every finished or
failed object in ``manifest.json`` (rewritten atomically after each), so

- a second run skips the objects already done and finishes the rest,
- one failing object is recorded with its error while the others go on,
- Ctrl-C stops cleanly: running jobs remove their partial folders, the manifest keeps
  what finished, and the exit status says the run was interrupted.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from .atomic import atomic_write, ensure_writable_dir
from .errors import CgenError
from .grasp import Grasp, ObjectMesh
from .hand_model import HandModel
from .results import ExportOptions, check_options, write_object_results

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "cgen-tool.batch"
MANIFEST_VERSION = 1


class GraspSource(Protocol):
    """Where a batch gets its grasps for an object. Must pickle (it travels to workers)."""

    def describe(self) -> dict[str, Any]: ...

    def grasps(self, obj: ObjectMesh, name: str) -> list[Grasp]: ...


@dataclass(frozen=True)
class ParamsSource:
    """Grasps read from parameter files: ``<folder>/<name>.json`` or ``<folder>/<name>/grasps.json``."""

    folder: Path

    def describe(self) -> dict[str, Any]:
        return {"source": "params", "folder": str(self.folder)}

    def grasps(self, obj: ObjectMesh, name: str) -> list[Grasp]:
        from exporters.params import read_params

        for candidate in (self.folder / f"{name}.json", self.folder / name / "grasps.json"):
            if candidate.exists():
                return read_params(candidate)
        raise CgenError(f"{self.folder}: no grasp parameters for '{name}' ({name}.json or {name}/grasps.json)")


@dataclass(frozen=True)
class BatchJob:
    name: str
    path: Path
    units: str | None


@dataclass
class ObjectRecord:
    """One object's line in the manifest."""

    input: str
    status: str                      # "done" or "failed"
    outputs: list[str] = field(default_factory=list)
    grasps: int = 0
    scores: dict[str, float] = field(default_factory=dict)
    units_note: str = ""
    error: str = ""
    seconds: float = 0.0


def find_inputs(input_dir: Path) -> list[BatchJob]:
    """The assets of a folder, one job each; two files with the same stem are a name clash."""
    from .assets import SUPPORTED_SUFFIXES

    if not input_dir.is_dir():
        raise CgenError(f"{input_dir}: input folder not found")
    files = sorted(p for p in input_dir.iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES)
    if not files:
        raise CgenError(f"{input_dir}: no object files ({', '.join(SUPPORTED_SUFFIXES)})")
    seen: dict[str, Path] = {}
    for path in files:
        if path.stem in seen:
            raise CgenError(f"{input_dir}: name clash: {seen[path.stem].name} and {path.name} would both write '{path.stem}'")
        seen[path.stem] = path
    return [BatchJob(name=p.stem, path=p, units=None) for p in files]


# -- worker side ----------------------------------------------------------------------

class _Worker:
    """What one worker process keeps between its jobs: hand models for each side."""

    def __init__(self) -> None:
        self.hands: dict[str, HandModel] = {}

    def hand_for(self, side: str) -> HandModel:
        if side not in self.hands:
            self.hands[side] = HandModel.builtin(side)
        return self.hands[side]


_worker: _Worker | None = None  # per process, set by _init_worker


def _init_worker(threads: int) -> None:
    import torch

    global _worker
    torch.set_num_threads(threads)
    _worker = _Worker()


def run_job(job: BatchJob, out_dir: Path, source: GraspSource, options: ExportOptions) -> ObjectRecord:
    """Load, get grasps, write the results folder; any failure becomes a failed record."""
    from .assets import load_object

    worker = _worker or _Worker()
    start = time.perf_counter()
    try:
        loaded = load_object(job.path, units=job.units)
        grasps = source.grasps(loaded.mesh, job.name)
        folder = write_object_results(out_dir, job.name, loaded.mesh, grasps, worker.hand_for, options)
        scores = {}
        for key in sorted({k for g in grasps for k in g.scores}):
            scores[key] = float(np.mean([g.scores[key] for g in grasps if key in g.scores]))
        return ObjectRecord(input=str(job.path), status="done", grasps=len(grasps), scores=scores,
                            outputs=sorted(p.name for p in folder.iterdir()), units_note=loaded.note,
                            seconds=round(time.perf_counter() - start, 3))
    except CgenError as exc:
        return ObjectRecord(input=str(job.path), status="failed", error=str(exc),
                            seconds=round(time.perf_counter() - start, 3))
    except Exception as exc:  # a bug or an unexpected file: record it, keep the batch going
        return ObjectRecord(input=str(job.path), status="failed", error=f"{exc.__class__.__name__}: {exc}",
                            seconds=round(time.perf_counter() - start, 3))


# -- main side ------------------------------------------------------------------------

def read_manifest(out_dir: Path) -> dict[str, Any]:
    path = out_dir / MANIFEST
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CgenError(f"{path}: cannot read the batch manifest ({exc}); move it away to start afresh")
    if data.get("format") != MANIFEST_FORMAT:
        raise CgenError(f"{path}: not a cgen-tool batch manifest")
    return data


def write_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    with atomic_write(out_dir / MANIFEST, "w") as handle:
        json.dump(manifest, handle, indent=1)


@dataclass
class BatchSummary:
    done: int
    failed: int
    skipped: int
    interrupted: bool
    manifest: Path


def run_batch(input_dir: Path, out_dir: Path, source: GraspSource, options: ExportOptions = ExportOptions(),
              workers: int = 1, units: str | None = None, progress: Callable | None = None) -> BatchSummary:
    """Run (or resume) a batch; see the module docstring."""
    check_options(options)
    jobs = [BatchJob(j.name, j.path, units) for j in find_inputs(Path(input_dir))]
    out_dir = ensure_writable_dir(out_dir)
    manifest = read_manifest(out_dir) or {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "objects": {},
    }
    manifest["input"] = str(Path(input_dir).resolve())
    manifest["settings"] = {**source.describe(), **asdict(options), "workers": workers, "units": units}
    records = manifest["objects"]
    todo = []
    for job in jobs:
        if (out_dir / job.name).is_dir() and records.get(job.name, {}).get("status", "done") == "done":
            records.setdefault(job.name, asdict(ObjectRecord(input=str(job.path), status="done")))
        else:
            todo.append(job)
    skipped = len(jobs) - len(todo)
    write_manifest(out_dir, manifest)

    bar = progress(total=len(jobs), initial=skipped) if progress else None
    interrupted = False

    def finish(job: BatchJob, record: ObjectRecord) -> None:
        records[job.name] = asdict(record)
        write_manifest(out_dir, manifest)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{job.name}: {record.status}")

    try:
        if workers <= 1:
            for job in todo:
                finish(job, run_job(job, out_dir, source, options))
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(threads,)) as pool:
                pending: dict[Future, BatchJob] = {pool.submit(run_job, j, out_dir, source, options): j for j in todo}
                try:
                    while pending:
                        finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                        for future in finished:
                            finish(pending.pop(future), future.result())
                except KeyboardInterrupt:
                    for future in pending:
                        future.cancel()
                    raise
    except KeyboardInterrupt:
        interrupted = True
        write_manifest(out_dir, manifest)
    finally:
        if bar is not None:
            bar.close()
    statuses = [records[j.name]["status"] for j in jobs if j.name in records]
    return BatchSummary(done=statuses.count("done") - skipped, failed=statuses.count("failed"), skipped=skipped,
                        interrupted=interrupted, manifest=out_dir / MANIFEST)
