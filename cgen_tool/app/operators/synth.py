"""``synth``: a training set synthesised from grasp-taxonomy templates, resumable."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cgen_tool.app.registry import Context, ExecutorParams, operator, param, seed_param
from cgen_tool.core.errors import CgenError


@dataclass(kw_only=True)
class SynthParams(ExecutorParams):
    out: Path = param(help="Dataset folder; an existing one is resumed.", dir_only=True)
    objects: tuple[str, ...] = param(help="train | val | train:N (N spread over the families) | two | two_val "
                                          "(objects for two hands) | hands:N (posed hands) | a library entry "
                                          "(bottle/7) | a mesh file | a folder of mesh files. Repeat for more.",
                                     multiple=True)
    hands: str = param("one", "one: one-hand grasps (presets/grasps/); two: pairs, a right and a left hand "
                              "holding the object together (presets/grasps_two/).", choices=("one", "two"))
    per_object: int = param(20, "Grasps (or pairs) to synthesise on each object.", minimum=1)
    workers: int = param(2, "Worker processes (one torch thread each).", minimum=1)
    seed: int = seed_param("Seed of the run (each object's own seed derives from it and its name).")
    templates: str | None = param(None, "Comma-separated grasp templates, or pair templates with --hands two "
                                        "(default: all of them).")
    batch: int | None = param(None, "Hypotheses optimised together per object.", minimum=1)
    long_sim: bool = param(False, "Also simulate 1 s and store that displacement (about 0.5 s more per grasp).")
    retry_failed: bool = param(False, "Run objects that failed before again.", is_flag=True)
    checkpoint: Path | None = param(None, "Folder of committable checkpoint shards (grasps only, ~3 kB per "
                                          "object): restored into --out first, then saved every --checkpoint-every "
                                          "objects, so a run spans checkouts.", dir_only=True)
    checkpoint_every: int = param(50, "Finished objects per checkpoint shard.", minimum=1)
    wait: bool = param(False, "When another run is writing OUT, wait for it to finish instead of failing at once.",
                       is_flag=True)

    def validate(self) -> None:
        if not self.objects:
            raise CgenError("--objects named no objects")


@dataclass
class SynthResult:
    manifest: dict[str, Any]   # the dataset's manifest.json, as written

    @property
    def exit_status(self) -> int:
        """3 when any object of the dataset failed (recorded in the manifest), as for batch."""
        return 3 if self.manifest["totals"]["failed"] else 0


@operator("synth", SynthParams)
def synth(params: SynthParams, ctx: Context) -> SynthResult:
    """Synthesise a training set: taxonomy templates closed onto objects, filtered for
    penetration, contact and stability; resumable, one object's failure never stops the rest."""
    from cgen_tool.synth.runner import synthesise_dataset
    from cgen_tool.synth.store import resolve_objects
    from cgen_tool.synth.bimanual import load_pair_templates
    from cgen_tool.synth.synthesiser import load_templates

    names = [t.strip() for t in params.templates.split(",") if t.strip()] if params.templates else None
    if names and params.hands == "two":   # unknown names fail here, with the list of known ones
        load_pair_templates(names)
    elif names:
        load_templates(names)
    config: dict[str, Any] = {}
    if params.batch:
        config["batch"] = params.batch
    if params.long_sim:
        config["sim_steps_long"] = 240
    specs = resolve_objects(list(params.objects))
    if not specs:
        raise CgenError("--objects named no objects")
    started = time.perf_counter()
    command = " ".join(["cgen-tool", *sys.argv[1:]]) if sys.argv[1:2] == ["synth"] else None
    manifest = synthesise_dataset(params.out, specs, per_object=params.per_object, seed=params.seed,
                                  workers=params.workers, templates=names, config=config,
                                  retry_failed=params.retry_failed, log=ctx.warn, checkpoint=params.checkpoint,
                                  checkpoint_every=params.checkpoint_every, command=command,
                                  progress=ctx.progress, cancel=ctx.cancel,
                                  executor=params.executor_choice(), wait=params.wait, hands=params.hands)
    totals = manifest["totals"]
    minutes = (time.perf_counter() - started) / 60.0
    what = "pairs" if params.hands == "two" else "grasps"
    ctx.log(f"{totals['done']} objects done, {totals['failed']} failed, {totals['grasps']} {what} "
            f"in {params.out} ({minutes:.1f} min this run)")
    return SynthResult(manifest)
