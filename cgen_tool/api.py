"""The Python API behind ``import cgen_tool``: the operators, called as functions.

    >>> import cgen_tool
    >>> result = cgen_tool.generate("mug.obj", samples=20, side="right", seed=0)   # doctest: +SKIP
    >>> len(result.grasps), result.grasps[0].side                                  # doctest: +SKIP
    (20, 'right')
    >>> result.write("out/mug", preset="blender")                                  # doctest: +SKIP
    PosixPath('out/mug')

Everything here runs in this process, quietly (no progress bars, no prints). To watch
progress or cancel from another thread, run an operator with your own
:class:`~cgen_tool.app.registry.Context`: ``cgen_tool.operators()["batch"](params, ctx)``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cgen_tool.app.registry import Operator, registry
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.objects.loading import load_object as _load

__all__ = ["generate", "GenerateResult", "evaluate", "load_object", "operators"]


def operators() -> dict[str, Operator]:
    """Every operator by name (the built-in ones and those plugins install)."""
    return registry()


def load_object(path: str | os.PathLike, units: str | None = None, up: str | None = None) -> ObjectMesh:
    """An object asset (OBJ, PLY, STL, OFF, GLB/GLTF, USD) in metres, standing up in the Y-up
    scene frame; ``units`` and ``up`` (``y``, ``z``, ``-y``, ``-z``) when the file does not
    say (default: the units detected from its size, up +Y)."""
    return _load(Path(path), units=units, up=up).mesh


@dataclass
class GenerateResult:
    """Grasps generated on one object, not yet written anywhere."""

    object: ObjectMesh
    grasps: list[Grasp]
    hand_for: Callable[[str], Any] = field(repr=False)   # the hands they were made with

    def write(self, folder: str | os.PathLike, preset: str = "blender", stage_format: str = "usda",
              mesh_format: str = "obj", previews: bool = True, exporters: tuple[str, ...] = ()) -> Path:
        """Write the results folder (``stage.usda``, ``grasps.json``, ``object.obj``, hand
        meshes, previews) at ``folder``, whole or not at all; returns it."""
        from cgen_tool.core.lock import output_lock
        from cgen_tool.results.folder import ExportOptions, check_options, write_object_results

        folder = Path(folder)
        options = ExportOptions(export_preset=preset, stage_format=stage_format, mesh_format=mesh_format,
                                previews=previews, exporters=tuple(exporters))
        check_options(options)
        with output_lock(folder, inside=False):
            return write_object_results(folder.parent, folder.name, self.object, self.grasps, self.hand_for, options)


def generate(object: str | os.PathLike | ObjectMesh, samples: int = 20, side: str = "right", seed: int = 0,
             preset: str = "balanced", candidates: float = 3.0, lock: str | None = None,
             model: str | os.PathLike | None = None, units: str | None = None,
             up: str | None = None, region: str | None = None, hold_test: bool = False) -> GenerateResult:
    """Grasps on ``object`` (a file or an :class:`ObjectMesh`), as ``cgen-tool generate``
    makes them: ``samples`` of them, ``side`` right, left, either or two (pairs: a two-hand
    model, the shipped one unless ``model`` names another), reproducible by ``seed``;
    ``up`` the file's up axis, ``region`` "grasp here" (``ball:X,Y,Z,R`` or
    ``box:X0,Y0,Z0,X1,Y1,Z1`` in the file's units and axes); ``hold_test`` scores each sample's
    six-direction hold (``hold_directions``, 2-6 s a sample)."""
    from cgen_tool.app.operators.generate import GenerateParams
    from cgen_tool.app.registry import check
    from cgen_tool.generation.pipeline import Generator

    params = GenerateParams(object=Path("<memory>") if isinstance(object, ObjectMesh) else Path(object),
                            samples=samples, side=side, seed=seed, preset=preset, candidates=candidates,
                            lock=lock, model=Path(model) if model else None, units=units, up=up, region=region,
                            hold_test=hold_test)
    check(params)
    mesh = object if isinstance(object, ObjectMesh) else load_object(object, units, up)
    generator = Generator.load(params.model_path())
    return GenerateResult(mesh, generator(mesh, params.request()), generator.hand_for)


def evaluate(results: str | os.PathLike | GenerateResult, simulate: bool = True, workers: int = 1,
             executor: str = "local", address: str | None = None) -> dict[str, dict[str, float]]:
    """The literature's metrics (penetration, contact, drop-test displacement, diversity):
    over a results folder of ``generate``/``batch``, or over a :class:`GenerateResult`.
    ``executor="ray"`` measures on a Ray cluster (``address``: ``auto`` or ``HOST:PORT``;
    None starts a private runtime of ``workers`` CPUs). Batches and synthesis run on Ray
    through their operators: ``cgen_tool.operators["batch"](..., executor="ray")``."""
    from cgen_tool.core.executor import ExecutorChoice
    from cgen_tool.evaluation.report import evaluate_folder, evaluate_objects

    if executor not in ("local", "ray"):
        raise CgenError(f"executor must be 'local' or 'ray', got {executor!r}")
    choice = ExecutorChoice(executor, address)
    if isinstance(results, GenerateResult):
        if not results.grasps:
            raise CgenError("no grasps to evaluate")
        return evaluate_objects([(results.object.name, results.object, results.grasps)], simulate, workers,
                                executor=choice)
    return evaluate_folder(Path(results), simulate, workers=workers, executor=choice)


