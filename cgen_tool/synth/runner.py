"""Synthesising a dataset: every object of a list through the synthesiser, resumably.

Objects run as independent tasks on an executor (:mod:`cgen_tool.core.executor`), each
seeded from the run's seed and the object's name, so results do not depend on the order
or the number of workers. The manifest is rewritten atomically after every object, and
object files are written atomically before the manifest names them (:mod:`cgen_tool.synth.store`),
so a run stopped at any point resumes where it stopped: finished objects are skipped, and
an object that failed (a corrupt file, a mesh the synthesiser cannot use) is recorded with
its error and does not stop the others.
"""

from __future__ import annotations

import functools
import json
import time
import traceback
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.cancel import CancelToken
from cgen_tool.core.errors import CgenError
from cgen_tool.core.executor import Executor, ExecutorChoice, Failure, running_on
from cgen_tool.core.lock import output_lock
from cgen_tool.synth.store import (FORMAT, N_POINTS, build_mesh, differing_settings, object_seed, read_manifest,
                                   write_manifest, write_object)

# Workers are replaced every few dozen objects: a worker's memory grows with each object
# (about 1 GB an hour, measured), which a run of many hours cannot afford.
OBJECTS_PER_WORKER = 40

# ------------------------------------------------------------------------------- worker

_WORKER: dict[str, Any] = {}


def _worker_init(config: dict[str, Any], templates: list[str], hands: str = "one") -> None:
    """Per process: one synthesiser (of pairs, for ``hands == "two"``), kept while the settings stay the same."""
    key = json.dumps([config, templates, hands], sort_keys=True)
    if _WORKER.get("key") == key:
        return                      # same settings in this process: keep the synthesiser
    from cgen_tool.hand.model import HandModel
    from cgen_tool.synth.synthesiser import SynthesisConfig, Synthesiser, load_templates

    hand = HandModel.builtin("right")
    config = dict(config)
    for key in ("wrap_diagonal_deg", "hook_diagonal_deg"):
        config[key] = tuple(config[key])
    config["gravity"] = tuple(config["gravity"])
    if hands == "two":
        from cgen_tool.synth.bimanual import PairSynthesiser, hand_templates, load_pair_templates

        pairs = load_pair_templates(templates)
        synth = Synthesiser(hand, hand_templates(pairs, hand), SynthesisConfig(**config))
        _WORKER["synth"] = PairSynthesiser(pairs, synth=synth)
    else:
        _WORKER["synth"] = Synthesiser(hand, load_templates(templates, hand), SynthesisConfig(**config))
    _WORKER["key"] = key


def _run_object(out_dir: str, spec: dict[str, Any], per_object: int, seed: int,
                mesh_file: Path | None = None) -> dict[str, Any]:
    """Synthesise one object and write its file; never raises (errors come back as a record).
    ``mesh_file``: a local copy of the spec's file, where the spec's path is another machine's."""
    from cgen_tool.synth.bimanual import PairSynthesiser
    from cgen_tool.synth.synthesiser import SCORE_NAMES, SynthesisStats

    started = time.perf_counter()
    record: dict[str, Any] = {"name": spec["name"], "spec": spec}
    try:
        synth = _WORKER["synth"]
        mesh = build_mesh({**spec, "path": str(mesh_file)} if mesh_file is not None else spec)
        own_seed = object_seed(seed, spec["name"])
        stats = SynthesisStats()
        results = synth.synthesise(mesh, per_object, seed=own_seed, stats=stats)
        # one row per result: a grasp's pose | shape | trans, or a pair's right hand's then its left's
        width = (48 + synth.hand.shape_dim + 3) * (2 if isinstance(synth, PairSynthesiser) else 1)
        params = np.zeros((len(results), width), dtype=np.float32)
        scores = np.full((len(results), len(SCORE_NAMES)), np.nan, dtype=np.float32)
        for k, (*hands, _, sc) in enumerate(results):
            params[k] = np.concatenate([np.concatenate([g.pose, g.shape, g.trans]) for g in hands])
            scores[k] = [sc.get(name, np.nan) for name in SCORE_NAMES]
        target = write_object(Path(out_dir), spec, mesh, own_seed, params, [t for *_, t, _ in results], scores)
        record.update(status="done", file=target.name, grasps=len(results), stats=stats.as_dict())
    except CgenError as exc:
        record.update(status="failed", error=str(exc))
    except Exception as exc:  # a mesh the pipeline chokes on must not stop the run
        last = traceback.extract_tb(exc.__traceback__)[-1]
        record.update(status="failed", error=f"{exc.__class__.__name__}: {exc} (at {Path(last.filename).name}:{last.lineno})")
    record["seconds"] = round(time.perf_counter() - started, 2)
    return record


def _run_shipped_object(task: tuple[dict[str, Any], bytes | None], per_object: int, seed: int
                        ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """:func:`_run_object` on a worker without this machine's files: the spec's mesh file
    comes as bytes, and the object's dataset file goes back as bytes."""
    import tempfile

    spec, data = task
    with tempfile.TemporaryDirectory(prefix="cgen-tool-synth-") as temp:
        mesh_file = None
        if data is not None:
            mesh_file = Path(temp) / Path(spec["path"]).name
            mesh_file.write_bytes(data)
        (Path(temp) / "out").mkdir()
        record = _run_object(str(Path(temp) / "out"), spec, per_object, seed, mesh_file)
        files = {p.name: p.read_bytes() for p in (Path(temp) / "out").iterdir() if p.is_file()}
    return record, files


def _shipped_task(spec: dict[str, Any]) -> tuple[dict[str, Any], bytes | None]:
    if spec.get("kind") != "file":
        return spec, None          # a library object: every worker builds it from its own copy
    try:
        return spec, Path(spec["path"]).read_bytes()
    except OSError:
        return spec, None          # the worker reports the file as unreadable, as a local run would


def _settings(per_object: int, seed: int, templates: list[str], overrides: dict[str, Any],
              hands: str = "one") -> dict[str, Any]:
    """What a resumed run must agree on: the request, not the synthesiser's defaults (those are
    recorded per run, so a run resumed with a newer version of the code is still accepted)."""
    from cgen_tool.hand.model import HandModel

    hand = HandModel.builtin("right")
    one = f"pose[48] (MANO axis-angle) | shape[{hand.shape_dim}] | trans[3] (metres)"
    return {
        "per_object": per_object, "seed": seed, "templates": templates, "points": N_POINTS,
        "hand": "builtin", "side": "two" if hands == "two" else "right", "shape_dim": hand.shape_dim,
        "params_layout": one if hands != "two" else f"right hand: {one}, then left hand: the same",
        "overrides": json.loads(json.dumps(overrides, sort_keys=True)),
    }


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
                       retry_failed: bool = False, progress: bool | Callable[..., Any] = True,
                       log: Callable[[str], None] | None = None, command: str | None = None,
                       checkpoint: Path | None = None, checkpoint_every: int = 50,
                       cancel: CancelToken | None = None, executor: Executor | ExecutorChoice | None = None,
                       wait: bool = False, hands: str = "one") -> dict[str, Any]:
    """Synthesise ``per_object`` grasps on each object into ``out_dir``; resumes a previous run.

    Returns the manifest. ``config`` overrides :class:`~cgen_tool.synth.synthesiser.SynthesisConfig`
    fields. A folder holding a run with other settings (seed, grasps per object,
    templates, overrides) is refused rather than mixed; each run records the full config.
    With ``checkpoint`` (see :mod:`cgen_tool.synth.checkpoint`) the objects saved there are
    restored first, and a shard is saved every ``checkpoint_every`` finished objects and
    at the end. ``progress``: True for a progress bar on stderr, or a factory of bars
    (``progress(total=, desc=, unit=)``, as tqdm). ``cancel`` stops the run between objects;
    ``executor`` defaults to a local pool of ``workers`` one-thread processes (an
    :class:`~cgen_tool.core.executor.ExecutorChoice` of Ray: mesh files go with the tasks and
    the objects' files come back to be written here). The folder is
    locked for the run (:mod:`cgen_tool.core.lock`): another run on it makes this one fail
    at once, or, with ``wait``, wait for it and then resume. ``hands="two"``: pairs of a right
    and a left hand holding each object together (:mod:`cgen_tool.synth.bimanual`; ``templates``
    are then pair templates and ``per_object`` counts pairs).
    """
    out_dir = ensure_writable_dir(out_dir)
    with output_lock(out_dir, inside=True, wait=wait, command=command, on_wait=log):
        return _synthesise(out_dir, objects, per_object, seed, workers, templates, config, retry_failed, progress,
                           log, command, checkpoint, checkpoint_every, cancel, executor, hands)


def _synthesise(out_dir: Path, objects: list[dict[str, Any]], per_object: int, seed: int, workers: int,
                templates: list[str] | None, config: dict[str, Any] | None, retry_failed: bool,
                progress: bool | Callable[..., Any], log: Callable[[str], None] | None, command: str | None,
                checkpoint: Path | None, checkpoint_every: int, cancel: CancelToken | None,
                executor: Executor | ExecutorChoice | None, hands: str = "one") -> dict[str, Any]:
    from cgen_tool.synth.bimanual import pair_template_names
    from cgen_tool.synth.synthesiser import SynthesisConfig, template_names

    known = {f.name for f in fields(SynthesisConfig)}
    unknown = set(config or {}) - known
    if unknown:
        raise CgenError(f"unknown synthesis settings {sorted(unknown)}")
    full_config = asdict(SynthesisConfig(**(config or {})))
    full_config = json.loads(json.dumps(full_config))     # tuples -> lists, as they read back
    names = sorted(templates) if templates else (pair_template_names() if hands == "two" else template_names())
    settings = _settings(per_object, seed, names, config or {}, hands)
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
    if progress is True:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="synth", unit="object", dynamic_ncols=True, file=sys.stderr)
    elif progress:
        bar = progress(total=len(todo), desc="synth", unit="object")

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
        entry.clear()
        entry.update(record)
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

    with running_on(executor, workers, _worker_init, (full_config, names, hands), threads=1,
                    tasks_per_worker=OBJECTS_PER_WORKER) as pool:
        if pool.shares_files:
            run_object = functools.partial(_run_object, str(out_dir), per_object=per_object, seed=seed)
            tasks: list[Any] = todo
        else:   # a cluster: mesh files travel with the tasks, the dataset files come back to be written here
            run_object = functools.partial(_run_shipped_object, per_object=per_object, seed=seed)
            tasks = [_shipped_task(spec) for spec in todo]
        try:
            for index, outcome in pool.map_unordered(run_object, tasks, cancel):
                if isinstance(outcome, Failure):
                    outcome = {"name": todo[index]["name"], "spec": todo[index], "status": "failed", "seconds": 0.0,
                               "error": outcome.error}
                elif not pool.shares_files:
                    outcome, files = outcome
                    for name, data in files.items():
                        with atomic_write(out_dir / Path(name).name) as handle:
                            handle.write(data)
                finish(outcome)
                if cancel is not None:
                    cancel.raise_if_cancelled()
        finally:
            if bar is not None:
                bar.close()
            account()
            run["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            write_manifest(out_dir, manifest)
            if checkpoint is not None:
                save()
    return manifest


