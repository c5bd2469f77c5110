"""Synthesised training data on disk: one ``.npz`` per object and a manifest, resumable.

Layout of a dataset folder (``cgen-tool synth --out DIR``)::

    DIR/manifest.json        what was asked for, and per object: done / failed, counts, timings
    DIR/<object>.npz         one per finished object (``/`` in library names becomes ``__``)

Each object file holds

    name          the object's name (str)
    spec          how to rebuild its mesh, JSON (library entry, file, ...)
    points        [2048, 3] float32  surface samples, metres, the object's own frame
    normals       [2048, 3] float32  their outward unit normals
    params        [K, 48 + S + 3] float32  per grasp: pose (MANO layout axis-angle), shape, translation
    templates     [K] str  the taxonomy template each grasp was closed from
    scores        [K, M] float32  quality scores, named by
    score_names   [M] str  (see :data:`cgen_tool.synth.synthesiser.SCORE_NAMES`)
    seed          the object's seed

Grasps are right hands stored as parameters only; maps and meshes are recomputed from
them (``cgen_tool.learn.maps_build``). The manifest is rewritten atomically after every
object, and object files are written atomically before the manifest names them, so a
run stopped at any point resumes where it stopped: finished objects are skipped, an
object that failed (a corrupt file, a mesh the synthesiser cannot use) is recorded with
its error and does not stop the others. Objects run in a pool of worker processes,
each seeded from the run's seed and the object's name, so results do not depend on the
order or the number of workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import signal
import sys
import time
import traceback
import zlib
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, fields
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from cgen_tool.core import manifest as manifest_file
from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.interrupts import StopRequest

if TYPE_CHECKING:
    from cgen_tool.core.types import Grasp, ObjectMesh

FORMAT = "cgen-synth/1"
MANIFEST = "manifest.json"
N_POINTS = 2048
# A worker that dies (not an exception: the process itself) takes the objects it was
# running with it; each is retried this many times before it is recorded as failed.
OBJECTS_PER_WORKER = 40
MAX_CRASHES = 2


# ------------------------------------------------------------------------- object specs

def file_name(name: str) -> str:
    """The object file of an object name: ``bottle/7`` -> ``bottle__7.npz``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("/", "__"))
    return f"{safe}.npz"


def resolve_objects(items: list[str]) -> list[dict[str, Any]]:
    """Object specs from command-line items, in order, without duplicates.

    Each item is a library split (``train``, ``val``), a split with a count spread over
    its families (``train:200``), a library entry (``bottle/7``, ``pybullet/mug``), a
    mesh file, or a folder of mesh files. A spec is a small JSON-able dict:
    ``{"name", "kind": "library" | "file", ...}``.
    """
    from cgen_tool.objects import library as library_module
    from cgen_tool.objects.loading import SUPPORTED_SUFFIXES

    specs: list[dict[str, Any]] = []
    for item in items:
        split, _, count = item.partition(":")
        if split in ("train", "val"):
            chosen = library_module.library(split)
            if count:
                try:
                    n = int(count)
                except ValueError:
                    raise CgenError(f"--objects {item}: the count after ':' must be a whole number")
                chosen = library_module.spread_over_families(chosen, n)
            specs += [{"name": s.name, "kind": "library"} for s in chosen]
            continue
        path = Path(item)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in SUPPORTED_SUFFIXES)
            if not files:
                raise CgenError(f"{path}: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) in this folder")
            specs += [{"name": p.stem, "kind": "file", "path": str(p.resolve())} for p in files]
        elif path.suffix.lower() in SUPPORTED_SUFFIXES or path.exists():
            specs.append({"name": path.stem, "kind": "file", "path": str(path.resolve())})
        elif library_module.library_entry(item) is not None:
            specs.append({"name": item, "kind": "library"})
        else:
            raise CgenError(f"--objects {item}: not a split (train, val), a library entry or a mesh file")
    seen: set[str] = set()
    unique = []
    for spec in specs:
        if spec["name"] in seen:
            continue
        seen.add(spec["name"])
        unique.append(spec)
    return unique


def build_mesh(spec: dict[str, Any]) -> ObjectMesh:
    """The :class:`ObjectMesh` of a spec; :class:`CgenError` naming the object if it cannot be read."""
    if spec["kind"] == "library":
        from cgen_tool.objects.library import build_object, library_entry

        entry = library_entry(spec["name"])
        if entry is None:
            raise CgenError(f"{spec['name']}: not in the object library")
        mesh = build_object(entry)
        mesh.name = spec["name"]
        return mesh
    if spec["kind"] == "file":
        from cgen_tool.objects.loading import load_object

        loaded = load_object(spec["path"], units=spec.get("units"))
        return loaded.mesh
    raise CgenError(f"{spec.get('name')}: unknown object kind {spec.get('kind')!r}")


def object_seed(seed: int, name: str) -> int:
    """The per-object seed: independent of the order objects run in."""
    return zlib.crc32(f"{seed}:{name}".encode())


# ------------------------------------------------------------------------------- worker

_WORKER: dict[str, Any] = {}


def _worker_init(config: dict[str, Any], templates: list[str], threads: int = 1) -> None:
    """Per process: one torch thread (two workers share two cores) and one synthesiser."""
    import torch

    if multiprocessing.parent_process() is not None:
        # A pool worker: Ctrl-C is the parent's to handle (it stops the workers), and a
        # worker must not outlive its parent (Linux: ask for SIGTERM when the parent dies).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    torch.set_num_threads(threads)
    key = json.dumps([config, templates], sort_keys=True)
    if _WORKER.get("key") == key:
        return                      # same settings in this process: keep the synthesiser
    from cgen_tool.hand.model import HandModel
    from cgen_tool.synth.synthesiser import SynthesisConfig, Synthesiser, load_templates

    hand = HandModel.builtin("right")
    config = dict(config)
    for key in ("wrap_diagonal_deg", "hook_diagonal_deg"):
        config[key] = tuple(config[key])
    config["gravity"] = tuple(config["gravity"])
    _WORKER["synth"] = Synthesiser(hand, load_templates(templates, hand), SynthesisConfig(**config))
    _WORKER["key"] = key


def _run_object(out_dir: str, spec: dict[str, Any], per_object: int, seed: int) -> dict[str, Any]:
    """Synthesise one object and write its file; never raises (errors come back as a record)."""
    from cgen_tool.synth.synthesiser import SCORE_NAMES, SynthesisStats

    started = time.perf_counter()
    record: dict[str, Any] = {"name": spec["name"], "spec": spec}
    try:
        import torch  # noqa: F401  (imported by the synthesiser; keeps errors below about the object)

        synth = _WORKER["synth"]
        mesh = build_mesh(spec)
        own_seed = object_seed(seed, spec["name"])
        stats = SynthesisStats()
        results = synth.synthesise(mesh, per_object, seed=own_seed, stats=stats)
        s = synth.hand.shape_dim
        params = np.zeros((len(results), 48 + s + 3), dtype=np.float32)
        scores = np.full((len(results), len(SCORE_NAMES)), np.nan, dtype=np.float32)
        for k, (grasp, _, sc) in enumerate(results):
            params[k] = np.concatenate([grasp.pose, grasp.shape, grasp.trans])
            scores[k] = [sc.get(name, np.nan) for name in SCORE_NAMES]
        target = write_object(Path(out_dir), spec, mesh, own_seed, params, [t for _, t, _ in results], scores)
        record.update(status="done", file=target.name, grasps=len(results), stats=stats.as_dict())
    except CgenError as exc:
        record.update(status="failed", error=str(exc))
    except Exception as exc:  # a mesh the pipeline chokes on must not stop the run
        last = traceback.extract_tb(exc.__traceback__)[-1]
        record.update(status="failed", error=f"{exc.__class__.__name__}: {exc} (at {Path(last.filename).name}:{last.lineno})")
    record["seconds"] = round(time.perf_counter() - started, 2)
    return record


def write_object(out_dir: Path, spec: dict[str, Any], mesh: ObjectMesh, own_seed: int, params: np.ndarray,
                 templates: list[str], scores: np.ndarray) -> Path:
    """One object file, atomically; its surface points are sampled here with the object's own
    seed, so a file rebuilt from a checkpoint has the points the synthesis run wrote."""
    from cgen_tool.objects.loading import sample_surface
    from cgen_tool.synth.synthesiser import SCORE_NAMES

    points, normals = sample_surface(mesh, N_POINTS, seed=own_seed)
    target = out_dir / file_name(spec["name"])
    with atomic_write(target) as handle:
        np.savez_compressed(
            handle, name=np.array(spec["name"]), spec=np.array(json.dumps(spec)),
            points=points.astype(np.float32), normals=normals.astype(np.float32),
            params=np.asarray(params, np.float32), templates=np.array(templates, dtype=str),
            scores=np.asarray(scores, np.float32), score_names=np.array(SCORE_NAMES), seed=np.array(own_seed),
        )
    return target


# ------------------------------------------------------------------------------ manifest

def read_manifest(out_dir: Path) -> dict[str, Any] | None:
    """A dataset folder's manifest, or None for a folder that has none yet."""
    return manifest_file.read_manifest(Path(out_dir) / MANIFEST, FORMAT, "synthesis")


def write_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    """The manifest with its totals brought up to date, written atomically."""
    done = [o for o in manifest["objects"].values() if o.get("status") == "done"]
    manifest["totals"] = {
        "objects": len(manifest["objects"]),
        "done": len(done),
        "failed": sum(o.get("status") == "failed" for o in manifest["objects"].values()),
        "grasps": sum(o.get("grasps", 0) for o in done),
        "seconds": round(sum(o.get("seconds", 0.0) for o in manifest["objects"].values()), 1),
    }
    manifest_file.write_manifest(Path(out_dir) / MANIFEST, manifest)


def _settings(per_object: int, seed: int, templates: list[str], overrides: dict[str, Any]) -> dict[str, Any]:
    """What a resumed run must agree on: the request, not the synthesiser's defaults (those are
    recorded per run, so a run resumed with a newer version of the code is still accepted)."""
    from cgen_tool.hand.model import HandModel

    hand = HandModel.builtin("right")
    return {
        "per_object": per_object, "seed": seed, "templates": templates, "points": N_POINTS,
        "hand": "builtin", "side": "right", "shape_dim": hand.shape_dim,
        "params_layout": f"pose[48] (MANO axis-angle) | shape[{hand.shape_dim}] | trans[3] (metres)",
        "overrides": json.loads(json.dumps(overrides, sort_keys=True)),
    }


def differing_settings(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The keys two runs' settings disagree on, for a message that says what to change."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _object_done(out_dir: Path, record: dict[str, Any] | None) -> bool:
    """Finished, and its file is there and readable (a file lost or torn means: run it again)."""
    if not record or record.get("status") != "done":
        return False
    path = out_dir / record.get("file", "")
    try:
        with np.load(path, allow_pickle=False) as data:
            return "params" in data.files
    except Exception:
        return False


# ----------------------------------------------------------------------------------- run

def synthesise_dataset(out_dir: Path, objects: list[dict[str, Any]], per_object: int = 20, seed: int = 0,
                       workers: int = 2, templates: list[str] | None = None, config: dict[str, Any] | None = None,
                       retry_failed: bool = False, progress: bool = True, log=None,
                       command: str | None = None, checkpoint: Path | None = None,
                       checkpoint_every: int = 50) -> dict[str, Any]:
    """Synthesise ``per_object`` grasps on each object into ``out_dir``; resumes a previous run.

    Returns the manifest. ``config`` overrides :class:`~cgen_tool.synth.synthesiser.SynthesisConfig`
    fields. A folder holding a run with other settings (seed, grasps per object,
    templates, overrides) is refused rather than mixed; each run records the full config.
    With ``checkpoint`` (see :mod:`cgen_tool.synth.checkpoint`) the objects saved there are
    restored first, and a shard is saved every ``checkpoint_every`` finished objects and
    at the end.
    """
    from cgen_tool.synth.synthesiser import SynthesisConfig, template_names

    out_dir = ensure_writable_dir(out_dir)
    known = {f.name for f in fields(SynthesisConfig)}
    unknown = set(config or {}) - known
    if unknown:
        raise CgenError(f"unknown synthesis settings {sorted(unknown)}")
    full_config = asdict(SynthesisConfig(**(config or {})))
    full_config = json.loads(json.dumps(full_config))     # tuples -> lists, as they read back
    names = sorted(templates) if templates else template_names()
    settings = _settings(per_object, seed, names, config or {})
    say = log or (lambda message: None)  # noqa: E731
    if checkpoint is not None:
        from cgen_tool.synth.checkpoint import restore_checkpoint, save_checkpoint

        restored = restore_checkpoint(checkpoint, out_dir, settings=settings, progress=progress, workers=workers)
        if restored:
            say(f"{restored} objects restored from the checkpoint {checkpoint}")
    manifest = read_manifest(out_dir)
    if manifest is None:
        manifest = {"format": FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "settings": settings,
                    "objects": {}}
    elif manifest.get("settings") != settings:
        differ = differing_settings(settings, manifest.get("settings", {}))
        raise CgenError(f"{out_dir}: holds a synthesis run with other settings ({', '.join(differ)}); "
                        "use another --out folder, or the same settings to resume it")
    for spec in objects:
        manifest["objects"].setdefault(spec["name"], {"status": "pending", "spec": spec})
    todo = []
    for spec in objects:
        record = manifest["objects"][spec["name"]]
        if _object_done(out_dir, record):
            continue
        if record.get("status") == "failed" and not retry_failed:
            continue
        todo.append(spec)
    run = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "workers": workers, "objects": 0, "grasps": 0,
           "config": full_config}
    if command:
        run["command"] = command
    manifest.setdefault("runs", []).append(run)
    wall = time.perf_counter()
    write_manifest(out_dir, manifest)
    say(f"{len(objects) - len(todo)} of {len(objects)} objects already done or failed; {len(todo)} to run")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="synth", unit="object", dynamic_ncols=True, file=sys.stderr)

    def account() -> None:
        """This run's share so far, kept current so that a killed run still has its figures."""
        finished = [e for e in (manifest["objects"][spec["name"]] for spec in todo)
                    if e.get("status") in ("done", "failed")]
        run.update(wall_seconds=round(time.perf_counter() - wall, 1), objects=len(finished),
                   grasps=sum(e.get("grasps", 0) for e in finished if e["status"] == "done"))

    unsaved = 0

    def save() -> None:
        nonlocal unsaved
        shard = save_checkpoint(out_dir, checkpoint)
        unsaved = 0
        if shard is not None:
            say(f"checkpoint: {shard}")

    def finish(record: dict[str, Any]) -> None:
        nonlocal unsaved
        entry = manifest["objects"][record["name"]]
        crashes = entry.get("crashes", 0)
        entry.clear()
        entry.update(record)
        if crashes:
            entry["crashes"] = crashes
        account()
        write_manifest(out_dir, manifest)
        if bar is not None:
            totals = manifest["totals"]
            bar.set_postfix(grasps=totals["grasps"], failed=totals["failed"], refresh=False)
            bar.update(1)
        if record["status"] == "failed":
            say(f"{record['name']}: failed: {record['error']}")
        unsaved += 1
        if checkpoint is not None and unsaved >= checkpoint_every:
            save()

    # `kill PID` stops a background run as cleanly as Ctrl-C: workers stopped, manifest intact.
    with StopRequest(signal.SIGTERM) as stop:
        try:
            if not todo:
                pass
            elif workers <= 1:
                import torch

                threads = torch.get_num_threads()
                try:
                    _worker_init(full_config, names, threads=1)
                    for spec in todo:
                        stop.raise_if_requested()
                        finish(_run_object(str(out_dir), spec, per_object, seed))
                finally:
                    torch.set_num_threads(threads)
            else:
                _run_pool(out_dir, todo, per_object, seed, workers, full_config, names, manifest, finish)
        finally:
            if bar is not None:
                bar.close()
            account()
            run["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            write_manifest(out_dir, manifest)
            if checkpoint is not None:
                save()
    return manifest


def _run_pool(out_dir: Path, todo: list[dict[str, Any]], per_object: int, seed: int, workers: int,
              config: dict[str, Any], templates: list[str], manifest: dict[str, Any], finish) -> None:
    """Objects in a process pool, at most ``workers`` in flight; a crashed worker costs only
    the objects it was running (retried, then recorded as failed)."""
    queue = list(todo)
    context = multiprocessing.get_context("spawn")   # no inherited torch/OpenMP/Open3D state
    while queue:
        # Workers are replaced every few dozen objects: a worker's memory grows with each object
        # (about 1 GB an hour, measured), which a run of many hours cannot afford.
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_init,
                                      initargs=(config, templates, 1), max_tasks_per_child=OBJECTS_PER_WORKER)
        running: dict[cf.Future, dict[str, Any]] = {}
        broken = False
        try:
            while queue or running:
                while queue and len(running) < workers and not broken:
                    spec = queue.pop(0)
                    running[pool.submit(_run_object, str(out_dir), spec, per_object, seed)] = spec
                if not running:
                    break
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    spec = running.pop(future)
                    try:
                        finish(future.result())
                    except BrokenProcessPool:
                        broken = True
                        entry = manifest["objects"][spec["name"]]
                        entry["crashes"] = entry.get("crashes", 0) + 1
                        if entry["crashes"] >= MAX_CRASHES:
                            finish({"name": spec["name"], "spec": spec, "status": "failed", "seconds": 0.0,
                                    "error": "the worker process died while synthesising this object"})
                        else:
                            queue.insert(0, spec)
                if broken:
                    for future, spec in list(running.items()):
                        queue.insert(0, spec)       # run again in a fresh pool
                    running.clear()
                    break
        except BaseException:
            # Interrupted (Ctrl-C): stop the workers now; what they were running is not in the
            # manifest yet, so a resumed run does it again.
            processes = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.terminate()
            for process in processes:
                process.join(5)
            raise
        finally:
            pool.shutdown(wait=not broken, cancel_futures=True)


# ------------------------------------------------------------------------------- reading

def read_object(path: Path) -> dict[str, Any]:
    """One object file as a dict of arrays (``spec`` decoded)."""
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in data.files}
    out["name"] = str(out["name"])
    out["spec"] = json.loads(str(out["spec"])) if "spec" in out else {}
    out["templates"] = [str(t) for t in out["templates"]]
    out["score_names"] = [str(s) for s in out.get("score_names", [])]
    return out


def iter_objects(out_dir: Path) -> Iterator[dict[str, Any]]:
    """The finished objects of a dataset folder, in manifest order."""
    manifest = read_manifest(out_dir)
    if manifest is None:
        raise CgenError(f"{out_dir}: no {MANIFEST}; not a synthesis folder")
    for name, record in manifest["objects"].items():
        if record.get("status") == "done" and (Path(out_dir) / record["file"]).exists():
            yield read_object(Path(out_dir) / record["file"])


def write_grasp_arrays(path: Path, grasps: list["Grasp"], **extra: float) -> None:
    """Right-hand grasps as ``pose``, ``shape`` and ``trans`` arrays (and ``extra`` values)
    in one ``.npz``, whole or not at all: how generated grasps are kept between runs."""
    with atomic_write(path) as handle:
        np.savez(handle, pose=np.stack([g.pose for g in grasps]), shape=np.stack([g.shape for g in grasps]),
                 trans=np.stack([g.trans for g in grasps]), **extra)


def read_grasp_arrays(path: Path) -> tuple[list["Grasp"], dict[str, np.ndarray]] | None:
    """The grasps :func:`write_grasp_arrays` stored at ``path`` and its extra values, or
    None when nothing is stored there."""
    from cgen_tool.core.types import Grasp

    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        grasps = [Grasp("right", p, s, t) for p, s, t in zip(data["pose"], data["shape"], data["trans"])]
        return grasps, {k: data[k] for k in data.files if k not in ("pose", "shape", "trans")}


def object_grasps(out_dir: Path, per_object: int | None = None) -> Iterator[tuple[str, ObjectMesh, list[Grasp]]]:
    """``(name, ObjectMesh, [Grasp])`` per finished object, for :mod:`cgen_tool.evaluate.report`:
    the object rebuilt from its spec and its first ``per_object`` grasps (right hands)."""
    from cgen_tool.core.types import Grasp
    from cgen_tool.hand.model import POSE_DIM

    manifest = read_manifest(out_dir)
    if manifest is None:
        raise CgenError(f"{out_dir}: no {MANIFEST}; not a synthesis folder")
    s = POSE_DIM + manifest["settings"]["shape_dim"]
    for obj in iter_objects(out_dir):
        params = obj["params"][:per_object].astype(np.float64)
        grasps = [Grasp("right", p[:POSE_DIM], p[POSE_DIM:s], p[s:]) for p in params]
        yield obj["name"], build_mesh(obj["spec"]), grasps


# ------------------------------------------------------------------------------ command

@click.command("synth")
@click.option("--out", "out_dir", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="Dataset folder; an existing one is resumed.")
@click.option("--objects", "object_items", multiple=True, required=True,
              help="train | val | train:N (N spread over the families) | a library entry (bottle/7) | "
                   "a mesh file | a folder of mesh files. Repeat for more.")
@click.option("--per-object", type=click.IntRange(min=1), default=20, show_default=True,
              help="Grasps to synthesise on each object.")
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True,
              help="Worker processes (one torch thread each).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--templates", default=None, help="Comma-separated grasp templates (default: all in presets/grasps/).")
@click.option("--batch", type=click.IntRange(min=1), default=None, help="Hypotheses optimised together per object.")
@click.option("--long-sim/--no-long-sim", default=False, show_default=True,
              help="Also simulate 1 s and store that displacement (about 0.5 s more per grasp).")
@click.option("--retry-failed", is_flag=True, help="Run objects that failed before again.")
@click.option("--checkpoint", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Folder of committable checkpoint shards (grasps only, ~3 kB per object): restored "
                   "into --out first, then saved every --checkpoint-every objects, so a run spans checkouts.")
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=50, show_default=True,
              help="Finished objects per checkpoint shard.")
def synth_command(out_dir: Path, object_items: tuple[str, ...], per_object: int, workers: int, seed: int,
                  templates: str | None, batch: int | None, long_sim: bool, retry_failed: bool,
                  checkpoint: Path | None, checkpoint_every: int) -> None:
    """Synthesise a training set: taxonomy templates closed onto objects, filtered for
    penetration, contact and stability; resumable, one object's failure never stops the rest."""
    from cgen_tool.synth.synthesiser import load_templates

    names = [t.strip() for t in templates.split(",") if t.strip()] if templates else None
    if names:
        load_templates(names)   # unknown names fail here, with the list of known ones
    config: dict[str, Any] = {}
    if batch:
        config["batch"] = batch
    if long_sim:
        config["sim_steps_long"] = 240
    specs = resolve_objects(list(object_items))
    if not specs:
        raise CgenError("--objects named no objects")
    started = time.perf_counter()
    manifest = synthesise_dataset(out_dir, specs, per_object=per_object, seed=seed, workers=workers,
                                  templates=names, config=config, retry_failed=retry_failed,
                                  log=lambda m: click.echo(m, err=True), checkpoint=checkpoint,
                                  checkpoint_every=checkpoint_every,
                                  command=" ".join(["cgen-tool", "synth", *sys.argv[2:]]) if sys.argv[1:2] == ["synth"] else None)
    totals = manifest["totals"]
    minutes = (time.perf_counter() - started) / 60.0
    click.echo(f"{totals['done']} objects done, {totals['failed']} failed, {totals['grasps']} grasps "
               f"in {out_dir} ({minutes:.1f} min this run)")
