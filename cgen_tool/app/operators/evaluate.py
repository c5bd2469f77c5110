"""``eval``: the literature's metrics over a results folder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import Context, ExecutorParams, operator, param


@dataclass(kw_only=True)
class EvalParams(ExecutorParams):
    results_dir: Path = param(help="A results folder of generate or batch.", argument=True)
    simulate: bool = param(True, "Run the pybullet stability test (0.15 s and 1 s); slower.")
    hold: bool = param(False, "Also run the six-direction hold test (1 s with gravity along each of +-x, +-y, "
                              "+-z; held when the object moves under 2 cm); up to about 40 times the stability "
                              "test.", is_flag=True)
    json: Path | None = param(None, "Where to write the metrics as JSON [default: RESULTS_DIR/eval.json].")
    workers: int = param(1, "Objects measured at once, one process each.", minimum=1)


@dataclass
class EvalResult:
    summary: dict[str, dict[str, float]]    # per object, and "overall"
    failed: dict[str, str]                  # objects that could not be measured: one-line errors

    @property
    def exit_status(self) -> int:
        return 3 if self.failed else 0


@operator("eval", EvalParams)
def evaluate(params: EvalParams, ctx: Context) -> EvalResult:
    """Measure the grasps in a results folder: penetration volume, contact ratio,
    simulation displacement, grasp type (thumb opposition, fingers and palm in contact,
    resting on an open palm), optionally the six-direction hold, and diversity, per object
    and overall.

    Each object's figures are cached (CGEN_TOOL_CACHE, default ~/.cache/cgen-tool) under
    a key of its mesh and grasps, so an interrupted or repeated run measures only what changed."""
    import json

    from cgen_tool.core.atomic import atomic_write, check_replaceable_file
    from cgen_tool.core.errors import CgenError
    from cgen_tool.core.paths import cache_dir
    from cgen_tool.evaluation.report import evaluate_folder, format_table

    def watched(results, total):
        bar = ctx.progress(total=total, desc="eval", unit="object")
        try:
            for item in results:
                bar.update(1)
                yield item
        finally:
            bar.close()

    json_path = params.json or Path(params.results_dir) / "eval.json"
    check_replaceable_file(json_path)
    failed: dict[str, str] = {}
    summary = evaluate_folder(params.results_dir, params.simulate, workers=params.workers,
                              cache=cache_dir() / "evaluation", progress=watched, cancel=ctx.cancel, failures=failed,
                              executor=params.executor_choice(), hold=params.hold)
    ctx.log(format_table(summary))
    for message in failed.values():
        ctx.warn(f"failed: {message}")
    document = {**summary, **({"failed": failed} if failed else {})}
    try:
        text = json.dumps(document, indent=1, allow_nan=False)
    except ValueError:
        raise CgenError(f"{params.results_dir}: a metric came out NaN or infinite; nothing written") from None
    with atomic_write(json_path, "w") as handle:
        handle.write(text + "\n")
    ctx.log(f"wrote {json_path}" + (f"; {len(failed)} objects failed" if failed else ""))
    return EvalResult(summary, failed)
