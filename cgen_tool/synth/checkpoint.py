"""Committable checkpoints of a synthesis run, so that a run of many hours spans sessions.

A dataset folder is not committed (its point clouds alone are about 100 MB for the
training split) and a fresh checkout does not have it. What cannot be recomputed
cheaply is the grasps, so a checkpoint keeps only those: per finished object its
grasp parameters, templates, scores and manifest record, about 3 kB. It is a folder of
append-only shards::

    CHECKPOINT/part-0000.npz   objects finished up to the first save
    CHECKPOINT/part-0001.npz   objects finished since, ...

so that committing it after every save adds each grasp to the history once. Restoring
rebuilds each object's mesh from its spec and samples its surface points with the
object's own seed, exactly as the run wrote them, then the run resumes where the
checkpoint stopped.

Each shard holds

    header     JSON: the run's settings, its runs so far, the score names
    names      [n] str        the objects, in the order they finished
    records    [n] str        their manifest records, JSON (status, spec, stats, timings)
    seeds      [n] int64      their own seeds
    counts     [n] int64      grasps per object (0 for a failed object)
    params     [sum(counts), 48 + S + 3] float32
    templates  [sum(counts)] str
    scores     [sum(counts), M] float32
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.executor import Failure, local_executor
from cgen_tool.synth.store import (FORMAT, build_mesh, differing_settings, params_width, read_manifest, read_object,
                                   write_manifest, write_object)

CHECKPOINT_FORMAT = "cgen-synth-checkpoint/1"


def _shards(checkpoint_dir: Path) -> list[Path]:
    return sorted(Path(checkpoint_dir).glob("part-*.npz"))


def read_checkpoint(checkpoint_dir: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """``(header of the newest shard, objects of all shards)``; ``(None, [])`` when there are none.

    Each object is a dict with ``name, record, seed, params, templates, scores``; an object
    saved again (failed, then done in a ``--retry-failed`` run) is read from its last shard.
    """
    header = None
    objects: dict[str, dict[str, Any]] = {}
    for path in _shards(checkpoint_dir):
        try:
            with np.load(path, allow_pickle=False) as data:
                shard = {k: data[k] for k in data.files}
            header = json.loads(str(shard["header"]))
            if header.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"format {header.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
            ends = np.cumsum(shard["counts"])
            starts = ends - shard["counts"]
            for i, name in enumerate(shard["names"]):
                rows = slice(int(starts[i]), int(ends[i]))
                objects[str(name)] = {"name": str(name), "record": json.loads(str(shard["records"][i])),
                                      "seed": int(shard["seeds"][i]), "params": shard["params"][rows],
                                      "templates": [str(t) for t in shard["templates"][rows]],
                                      "scores": shard["scores"][rows]}
        except CgenError:
            raise
        except Exception as exc:
            raise CgenError(f"{path}: not a readable synthesis checkpoint shard ({exc})") from exc
    return header, list(objects.values())


def save_checkpoint(out_dir: Path, checkpoint_dir: Path) -> Path | None:
    """Write a new shard with the objects of ``out_dir`` finished since the last one.

    Returns the shard written, or ``None`` when nothing new has finished. Safe to run
    beside a synthesis run writing ``out_dir``: its manifest and object files are only
    ever replaced whole.
    """
    manifest = read_manifest(Path(out_dir))
    if manifest is None:
        raise CgenError(f"{out_dir}: no manifest.json; not a synthesis folder")
    checkpoint_dir = ensure_writable_dir(checkpoint_dir)
    previous, saved = read_checkpoint(checkpoint_dir)
    if previous is not None and previous["settings"] != manifest["settings"]:
        raise CgenError(f"{checkpoint_dir}: holds a checkpoint of a run with other settings than {out_dir}")
    from cgen_tool.synth.synthesiser import SCORE_NAMES

    width = params_width(manifest["settings"])
    known = {o["name"]: o["record"]["status"] for o in saved}
    new = []
    for name, record in manifest["objects"].items():
        if record.get("status") not in ("done", "failed") or known.get(name) in (record["status"], "done"):
            continue
        entry = {"name": name, "record": record, "seed": 0, "params": np.zeros((0, width), np.float32),
                 "templates": [], "scores": np.zeros((0, len(SCORE_NAMES)), np.float32)}
        if record["status"] == "done":
            try:
                obj = read_object(Path(out_dir) / record["file"])
            except Exception:
                continue        # torn or missing: the run does this object again, so skip it here
            entry.update(seed=int(obj["seed"]), params=obj["params"], templates=obj["templates"], scores=obj["scores"])
        new.append(entry)
    if not new:
        return None
    header = {"format": CHECKPOINT_FORMAT, "dataset_format": FORMAT, "created": manifest.get("created"),
              "settings": manifest["settings"], "runs": manifest.get("runs", []), "score_names": list(SCORE_NAMES)}
    target = checkpoint_dir / f"part-{len(_shards(checkpoint_dir)):04d}.npz"
    with atomic_write(target) as handle:
        np.savez_compressed(
            handle, header=np.array(json.dumps(header)),
            names=np.array([e["name"] for e in new], dtype=str),
            records=np.array([json.dumps(e["record"], sort_keys=True) for e in new], dtype=str),
            seeds=np.array([e["seed"] for e in new], np.int64),
            counts=np.array([len(e["params"]) for e in new], np.int64),
            params=np.concatenate([e["params"] for e in new]).astype(np.float32),
            templates=np.array([t for e in new for t in e["templates"]], dtype=str),
            scores=np.concatenate([e["scores"] for e in new]).astype(np.float32),
        )
    return target


def restore_checkpoint(checkpoint_dir: Path, out_dir: Path, settings: dict[str, Any] | None = None,
                       progress: bool = True, workers: int = 1) -> int:
    """Rebuild in ``out_dir`` every checkpointed object it lacks; returns how many were rebuilt.

    ``out_dir`` may be empty (a fresh checkout) or hold part of the same run; a folder
    holding a run with other settings, or a checkpoint of other ``settings`` than a run
    asks for, is refused rather than mixed.
    """
    header, saved = read_checkpoint(checkpoint_dir)
    if header is None:
        return 0
    if settings is not None and header["settings"] != settings:
        differ = differing_settings(settings, header["settings"])
        raise CgenError(f"{checkpoint_dir}: a checkpoint of a run with other settings ({', '.join(differ)}); "
                        "use another --checkpoint folder, or the same settings to resume it")
    out_dir = ensure_writable_dir(out_dir)
    manifest = read_manifest(out_dir)
    if manifest is None:
        manifest = {"format": FORMAT, "created": header["created"], "settings": header["settings"],
                    "objects": {}, "runs": []}
    elif manifest["settings"] != header["settings"]:
        raise CgenError(f"{out_dir}: holds a synthesis run with other settings than the checkpoint {checkpoint_dir}")
    started = {run.get("started") for run in manifest.setdefault("runs", [])}
    manifest["runs"] += [run for run in header["runs"] if run.get("started") not in started]

    def lacks(obj: dict[str, Any]) -> bool:
        here = manifest["objects"].get(obj["name"], {})
        if obj["record"]["status"] == "done":
            return here.get("status") != "done" or not (out_dir / here.get("file", "")).is_file()
        return here.get("status") not in ("done", "failed")

    missing = [o for o in saved if lacks(o)]
    bar = None
    if progress and missing:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=len(missing), desc="restore", unit="object", dynamic_ncols=True, file=sys.stderr)
    # Meshes such as mugs take seconds to rebuild: a few thousand objects want both cores.
    executor = local_executor(workers if len(missing) > 1 else 1)
    try:
        for n, (index, outcome) in enumerate(executor.map_unordered(functools.partial(_rebuild, out_dir), missing), 1):
            obj = missing[index]
            if isinstance(outcome, Failure):
                raise CgenError(f"{checkpoint_dir}: cannot rebuild '{obj['name']}' from its checkpoint ({outcome.error})")
            manifest["objects"][obj["name"]] = obj["record"]
            if n % 50 == 0:
                write_manifest(out_dir, manifest)   # an interrupted restore keeps what it rebuilt
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        write_manifest(out_dir, manifest)
    return len(missing)


def _rebuild(out_dir: Path, obj: dict[str, Any]) -> str:
    """One checkpointed object's file, with its mesh rebuilt from the spec (in a worker)."""
    record = obj["record"]
    if record["status"] == "done":
        write_object(out_dir, record["spec"], build_mesh(record["spec"]), obj["seed"],
                     obj["params"], obj["templates"], obj["scores"])
    return obj["name"]
