"""How well each synthesised training grasp holds in every direction: labels for the data.

The synthesiser keeps a grasp when the object stays in its hand under a -y drop, which an
object resting on an upturned palm passes. To filter or weigh the training data by the
hold in every direction, each grasp of a synthesis checkpoint
(:mod:`cgen_tool.synth.checkpoint`) is labelled with six drops, what the selection ranked
candidates by before the hold test's stand-in of part hulls
(:func:`cgen_tool.generation.selection.stand_in_tests`): the object dropped for 35 steps into
the hand as one static body along each of the six directions of the hold test. That costs
about 0.6 s a grasp, where the full test (1 s per direction, a body per part) costs about 5 s:
2.6 h instead of 15 h for the 23k training grasps on 2 cores; its mean ranks candidates for
the full test with an area under the ROC curve of 0.87 (``bench/hold_selection.py``). Labels
are written as append-only shards, as checkpoints are, so a run of hours resumes and spans
sessions::

    LABELS/part-0000.npz   names [n] str, counts [n] int64, drops_cm [sum(counts), 6] float32

``drops_cm`` columns follow :data:`~cgen_tool.measure.physics.HOLD_GRAVITIES` (-y first), and
rows the object's grasps in the checkpoint's order.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.executor import Failure, local_executor
from cgen_tool.core.lock import output_lock
from cgen_tool.measure.physics import HOLD_LIMIT_CM
from cgen_tool.synth.checkpoint import read_checkpoint
from cgen_tool.synth.store import build_mesh, row_grasps


def read_labels(labels_dir: Path) -> dict[str, np.ndarray]:
    """``{object name: drops_cm [grasps, 6]}`` of every shard in ``labels_dir`` (empty if none)."""
    labels: dict[str, np.ndarray] = {}
    for path in sorted(Path(labels_dir).glob("part-*.npz")):
        try:
            with np.load(path, allow_pickle=False) as data:
                names, counts, drops = data["names"], data["counts"], data["drops_cm"]   # each read once
        except Exception as exc:
            raise CgenError(f"{path}: not a readable hold-label shard ({exc})") from exc
        labels.update((str(name), rows) for name, rows in zip(names, np.split(drops, np.cumsum(counts)[:-1])))
    return labels


def held_every_way(labels: dict[str, np.ndarray], limit_cm: float = HOLD_LIMIT_CM) -> dict[str, np.ndarray]:
    """``{object name: [grasps] bool}``: which grasps moved the object less than ``limit_cm``
    (the hold test's limit) in all six drops."""
    return {name: (drops < limit_cm).all(1) for name, drops in labels.items()}


def write_labels(labels_dir: Path, labels: dict[str, np.ndarray]) -> Path:
    """A new shard in ``labels_dir`` holding ``labels`` (``{name: drops_cm [grasps, 6]}``)."""
    labels_dir = ensure_writable_dir(labels_dir)
    target = labels_dir / f"part-{len(list(labels_dir.glob('part-*.npz'))):04d}.npz"
    with atomic_write(target) as handle:
        np.savez_compressed(handle, names=np.array(list(labels), dtype=str),
                            counts=np.array([len(v) for v in labels.values()], np.int64),
                            drops_cm=np.concatenate(list(labels.values())).astype(np.float32).reshape(-1, 6))
    return target


def object_drops(obj: dict[str, Any], shape_dim: int) -> np.ndarray:
    """``[grasps, 6]`` cm: each of a checkpointed object's grasps (right hands of the built-in
    hand) dropped along each hold direction (in a worker: the object is decomposed here)."""
    from cgen_tool.hand.model import HandModel
    from cgen_tool.measure import physics

    hand = HandModel.builtin("right")
    mesh = build_mesh(obj["record"]["spec"])
    faces = hand.faces.numpy()
    gravities = list(physics.HOLD_GRAVITIES.values())
    drops = []
    with physics.DropTest(mesh.vertices, mesh.faces) as drop:
        for row in obj["params"]:
            vertices = hand.skin_grasp(row_grasps(row, shape_dim)[0]).vertices[0].numpy().astype(np.float64)
            drops.append([run[0] for run in drop.displacements(vertices, faces, gravities, (physics.DROP_STEPS,))])
    return np.array(drops, np.float32).reshape(-1, 6)


def label_checkpoint(checkpoint_dir: Path, labels_dir: Path, workers: int = 2, save_every: int = 25,
                     limit: int | None = None, on_object: Callable[[str], None] | None = None) -> int:
    """Label every done object of the checkpoint that ``labels_dir`` lacks (at most ``limit``),
    ``workers`` at a time, a shard written each ``save_every`` objects; returns how many."""
    header, saved = read_checkpoint(checkpoint_dir)
    if header is None:
        raise CgenError(f"{checkpoint_dir}: no synthesis checkpoint shards (part-*.npz) here")
    if header["settings"].get("side") == "two" or header["settings"].get("hand", "builtin") != "builtin":
        raise CgenError(f"{checkpoint_dir}: hold labels are for one-hand grasps of the built-in hand")
    with output_lock(Path(labels_dir), inside=True):   # two runs would number their shards alike
        done = read_labels(labels_dir)
        todo = [o for o in saved if o["record"]["status"] == "done" and len(o["params"]) and o["name"] not in done]
        todo = todo[:limit]
        pending: dict[str, np.ndarray] = {}
        executor = local_executor(workers if len(todo) > 1 else 1, threads=1)
        task = functools.partial(object_drops, shape_dim=int(header["settings"]["shape_dim"]))
        for index, outcome in executor.map_unordered(task, todo):
            name = todo[index]["name"]
            if isinstance(outcome, Failure):
                raise CgenError(f"{checkpoint_dir}: cannot label '{name}' ({outcome.error})")
            pending[name] = outcome
            if on_object is not None:
                on_object(name)
            if len(pending) >= save_every:
                write_labels(labels_dir, pending)
                pending = {}
        if pending:
            write_labels(labels_dir, pending)
    return len(todo)
