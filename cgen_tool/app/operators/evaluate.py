"""``eval``: the literature's metrics over a results folder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import Context, operator, param


@dataclass(kw_only=True)
class EvalParams:
    results_dir: Path = param(help="A results folder of generate or batch.", argument=True)
    simulate: bool = param(True, "Run the pybullet stability test (0.15 s and 1 s); slower.")
    json: Path | None = param(None, "Where to write the metrics as JSON [default: RESULTS_DIR/eval.json].")
    workers: int = param(1, "Objects measured at once, one process each.", minimum=1)


@operator("eval", EvalParams)
def evaluate(params: EvalParams, ctx: Context) -> dict[str, dict[str, float]]:
    """Measure the grasps in a results folder: penetration volume, contact ratio,
    simulation displacement and diversity, per object and overall.

    Each object's figures are cached (CGEN_TOOL_CACHE, default ~/.cache/cgen-tool) under
    a key of its mesh and grasps, so an interrupted or repeated run measures only what changed."""
    import json

    from cgen_tool.core.atomic import atomic_write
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

    summary = evaluate_folder(params.results_dir, params.simulate, workers=params.workers,
                              cache=cache_dir() / "evaluation", progress=watched, cancel=ctx.cancel)
    ctx.log(format_table(summary))
    json_path = params.json or Path(params.results_dir) / "eval.json"
    with atomic_write(json_path, "w") as handle:
        json.dump(summary, handle, indent=1)
    ctx.log(f"wrote {json_path}")
    return summary
