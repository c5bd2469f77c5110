"""``train``: the ContactGen CVAE on a maps cache, resumable."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cgen_tool.app.registry import Context, operator, param, seed_param

MODEL_SIZES = ("cpu", "paper", "tiny")


@dataclass(kw_only=True)
class TrainParams:
    data: Path = param(help="Maps cache: an .npz file or a folder of .npz shards.")
    out: Path = param(help="Folder for last.pt, best.pt and history.json.")
    epochs: int = param(50, "Total epochs to reach (a resumed run trains the remainder).", minimum=1)
    batch_size: int = param(32, "Examples per optimisation step.", minimum=1)
    lr: float = param(1e-3, "Adam learning rate.", minimum=1e-12)
    seed: int = seed_param("Seed of the initialisation and the batches.")
    points: int | None = param(None, "Train on a random subset of this many points per example (e.g. 1024: "
                                     "faster).", minimum=16)
    kl_warmup: float = param(10.0, "Epochs over which the KL weight rises linearly from 0 to 0.05.", minimum=0.0)
    model: str | None = param(None, "Model size for a fresh run [default: cpu; a resumed run keeps its own].",
                              choices=MODEL_SIZES)
    resume: bool = param(True, "Continue from OUT/last.pt when it exists.")
    init: Path | None = param(None, "Start a fresh run from this model file's weights (fine-tuning), e.g. "
                                    "model/contactgen_cpu.pt on hand-on-hand data; a one-hand model on two-hand maps "
                                    "starts both hands from it.")
    export: Path | None = param(None, "At the end, also write an inference model file from best.pt.")
    latent_bank: bool = param(False, "With --export: store the posterior codes of the training maps in the model "
                                     "file, so that sampling draws from them rather than from the N(0, I) prior "
                                     "(the two-hand model's prior samples mix the two hands).", is_flag=True)
    threads: int | None = param(None, "CPU threads for torch [default: all cores; 1 is steadier on a busy "
                                      "machine].", minimum=1)
    progress: bool = param(True, "Show a progress bar.")
    wait: bool = param(False, "When another run is writing OUT, wait for it to finish instead of failing at once.",
                       is_flag=True)


@operator("train", TrainParams)
def train(params: TrainParams, ctx: Context) -> dict[str, Any]:
    """Train the ContactGen CVAE on a maps cache, resuming from OUT/last.pt."""
    from cgen_tool.core.errors import CgenError
    from cgen_tool.learn.training import (PRESETS, MapsCache, encode_latent_bank, export_model, load_model,
                                          train as train_model)

    if params.latent_bank and params.export is None:
        raise CgenError("--latent-bank stores codes in the exported model file: give --export too")
    config = PRESETS[params.model]() if params.model else None
    result = train_model(params.data, params.out, config, params.epochs, params.batch_size, params.lr, params.seed,
                         params.resume, kl_warmup_epochs=params.kl_warmup, n_points=params.points,
                         progress=params.progress, threads=params.threads, log=ctx.log,
                         wait=params.wait, init=params.init)
    ctx.log(f"trained {result['epoch']} epochs; checkpoints in {params.out} "
            f"(best validation loss {result['best_val']:.4g})")
    if params.export is not None:
        chosen = result["best"] or result["last"]
        bank = encode_latent_bank(load_model(chosen), MapsCache.load(params.data)) if params.latent_bank else None
        written = export_model(chosen, params.export, latent_bank=bank)
        ctx.log(f"wrote {written}" + (f" with the codes of {len(bank.mean)} training maps" if bank else ""))
    return result
