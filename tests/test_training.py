"""Maps cache, augmentation, the training loop (resume, checkpoints), model files and the train command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cgen_tool.learn.cvae import CVAEConfig
from cgen_tool.core.errors import CgenError
from cgen_tool.app.cli import cli
from cgen_tool.learn.training import (MapsCache, MapsDataset, encode_latent_bank, export_model, kl_weight, load_checkpoint, load_model,
                                random_rotations, synthetic_cache, train)

pytestmark = pytest.mark.usefixtures("one_thread")
TINY = CVAEConfig.tiny()


@pytest.fixture(scope="module")
def cache():
    return synthetic_cache(32, 256, seed=3)         # 8 objects x 4 grasps; 2 objects in "val"


@pytest.fixture(scope="module")
def cache_file(tmp_path_factory, cache):
    return cache.save(tmp_path_factory.mktemp("maps") / "maps.npz")


def run(cache, out, epochs, **kw):
    kw = {"config": TINY, "batch_size": 8, "lr": 2e-3, "seed": 0, "kl_warmup_epochs": 2, "progress": False,
          "log": lambda _msg: None, **kw}
    return train(cache, out, epochs=epochs, **kw)


# --------------------------------------------------------------------------- cache and dataset


def test_cache_round_trip_file_and_shards(tmp_path, cache, cache_file):
    loaded = MapsCache.load(cache_file)
    assert len(loaded) == 32 and loaded.n_points == 256
    assert loaded.part.dtype == np.int8 and loaded.direction.dtype == np.float16
    assert np.array_equal(loaded.points, cache.points) and np.array_equal(loaded.part, cache.part)
    assert list(loaded.indices("val")) == list(range(24, 32))
    folder = tmp_path / "shards"
    for i, (lo, hi) in enumerate([(0, 10), (10, 32)]):
        MapsCache(**{k: getattr(cache, k)[lo:hi] for k in
                     ("points", "normals", "contact", "part", "direction", "object_id", "split")}).save(folder / f"{i:03d}.npz")
    sharded = MapsCache.load(folder)
    assert np.array_equal(sharded.contact, loaded.contact) and list(sharded.split) == list(loaded.split)


def test_bad_caches_are_one_line_errors(tmp_path, cache):
    with pytest.raises(CgenError, match="not found"):
        MapsCache.load(tmp_path / "nope.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CgenError, match="no .npz"):
        MapsCache.load(tmp_path / "empty")
    np.savez(tmp_path / "partial.npz", points=cache.points)
    with pytest.raises(CgenError, match="missing normals"):
        MapsCache.load(tmp_path / "partial.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(CgenError, match="unreadable"):
        MapsCache.load(tmp_path / "junk.npz")
    fields = {k: getattr(cache, k) for k in ("points", "normals", "contact", "part", "direction", "object_id", "split")}
    with pytest.raises(CgenError, match="part labels"):
        MapsCache(**{**fields, "part": np.full_like(cache.part, 16)})
    with pytest.raises(CgenError, match="shape"):
        MapsCache(**{**fields, "contact": cache.contact[:, :10]})
    with pytest.raises(CgenError, match="split"):
        MapsCache(**{**fields, "split": np.full(32, "test")})


def test_random_rotations_are_proper_and_within_30_degrees():
    r = random_rotations(2000, generator=torch.Generator().manual_seed(0)).double()
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2000, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(r), torch.ones(2000, dtype=torch.float64), atol=1e-6)
    # R = Rz(c) Ry(b) Rx(a): b = -asin(R[2, 0]), a = atan2(R[2, 1], R[2, 2]), c = atan2(R[1, 0], R[0, 0])
    b = -torch.asin(r[:, 2, 0])
    a = torch.atan2(r[:, 2, 1], r[:, 2, 2])
    c = torch.atan2(r[:, 1, 0], r[:, 0, 0])
    angles = torch.stack([a, b, c], 1).abs()
    assert float(angles.max()) <= math.pi / 6 + 1e-6
    assert float(angles.max()) > math.radians(29)               # the whole range is used


def test_augmentation_rotates_points_and_normals_only(cache):
    plain = MapsDataset(cache, "train", augment=False).batch(np.arange(4))
    aug = MapsDataset(cache, "train", augment=True).batch(np.arange(4), torch.Generator().manual_seed(1))
    for i in range(4):
        p, q = plain.obj[i, :, :3].double(), aug.obj[i, :, :3].double()
        rot = torch.linalg.lstsq(p, q).solution.T                # q = p R^T
        assert torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
        assert not torch.allclose(rot, torch.eye(3, dtype=torch.float64), atol=1e-3)
        assert torch.allclose(plain.obj[i, :, 3:].double() @ rot.T, aug.obj[i, :, 3:].double(), atol=1e-5)
    # the maps live on the scene (object + hand), which rotates as a whole: they do not change
    assert torch.equal(plain.contact, aug.contact) and torch.equal(plain.part, aug.part)
    assert torch.equal(plain.direction, aug.direction)


def test_point_subsets(cache):
    train_set = MapsDataset(cache, "train", augment=True, n_points=100)
    b = train_set.batch(np.arange(3), torch.Generator().manual_seed(0))
    assert b.obj.shape == (3, 100, 6) and b.contact.shape == (3, 100) and b.direction.shape == (3, 100, 3)
    val_set = MapsDataset(cache, "val", augment=False, n_points=100)
    assert torch.equal(val_set.batch(np.arange(2)).obj, val_set.batch(np.arange(2)).obj)   # fixed subsets
    item = val_set[0]
    assert item["obj"].shape == (100, 6) and item["part"].dtype == torch.int64
    with pytest.raises(CgenError):
        MapsDataset(cache, "train", n_points=1000)


def test_kl_annealing_is_linear_then_flat():
    assert kl_weight(0, 100, 0.05) == 0.0
    assert math.isclose(kl_weight(50, 100, 0.05), 0.025)
    assert kl_weight(100, 100, 0.05) == kl_weight(1000, 100, 0.05) == 0.05
    assert kl_weight(0, 0, 0.05) == 0.05


# --------------------------------------------------------------------------- training loop


def test_resumed_training_equals_uninterrupted_training(tmp_path, cache):
    straight = run(cache, tmp_path / "straight", 4)
    run(cache, tmp_path / "resumed", 2)
    first = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert first["epoch"] == 2
    resumed = run(cache, tmp_path / "resumed", 4)
    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert a["epoch"] == b["epoch"] == 4 and a["step"] == b["step"] == 4 * 3
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [h["train"] for h in straight["history"]] == [h["train"] for h in resumed["history"]]


def test_checkpoints_history_and_best(tmp_path, cache):
    result = run(cache, tmp_path, 3)
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert set(ckpt) >= {"config", "model", "optimizer", "epoch", "step", "rng", "history", "best_val"}
    assert CVAEConfig.from_dict(ckpt["config"]) == TINY
    history = json.loads((tmp_path / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2, 3]
    vals = [h["val"]["total"] for h in history]
    assert math.isclose(result["best_val"], min(vals)) and math.isclose(ckpt["best_val"], min(vals))
    best = load_checkpoint(tmp_path / "best.pt")
    assert best["epoch"] == 1 + int(np.argmin(vals))
    assert history[0]["kl_weight"] < history[-1]["kl_weight"] == TINY.lambda_kl      # warmed up over 2 epochs
    assert not list(tmp_path.glob(".*.tmp"))                     # atomic writes leave no temporaries
    again = run(cache, tmp_path, 3)                              # nothing left to do
    assert again["epoch"] == 3 and len(again["history"]) == 3


def test_resume_refuses_a_different_config_and_no_resume_starts_over(tmp_path, cache):
    run(cache, tmp_path, 1)
    other = CVAEConfig.from_dict({**TINY.to_dict(), "latent": 8})
    with pytest.raises(CgenError, match="different model config"):
        run(cache, tmp_path, 2, config=other)
    fresh = run(cache, tmp_path, 1, config=other, resume=False)
    assert fresh["epoch"] == 1
    assert CVAEConfig.from_dict(load_checkpoint(tmp_path / "last.pt")["config"]).latent == 8
    resumed = run(cache, tmp_path, 2, config=None)               # None: the checkpoint's own config
    assert resumed["epoch"] == 2


def test_corrupt_last_checkpoint_is_a_one_line_error_with_a_way_out(tmp_path, cache):
    (tmp_path / "last.pt").write_bytes(b"half a checkpoint")
    with pytest.raises(CgenError, match="no-resume") as info:
        run(cache, tmp_path, 1)
    assert "\n" not in str(info.value)
    assert run(cache, tmp_path, 1, resume=False)["epoch"] == 1


def test_training_reduces_the_loss(tmp_path, cache):
    result = run(cache, tmp_path, 15, lr=3e-3)
    rec = [h["train"]["rec"] for h in result["history"]]
    assert rec[-1] < 0.7 * rec[0]


# --------------------------------------------------------------------------- model files


@pytest.fixture(scope="module")
def trained_dir(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("run")
    run(cache, out, 2)
    return out


def test_export_and_load_round_trip(tmp_path, trained_dir, cache):
    path = export_model(trained_dir / "best.pt", tmp_path / "model.pt")
    model = load_model(path)
    assert not model.training and model.metadata["epoch"] >= 1 and model.metadata["parameters"] > 0
    ckpt = load_checkpoint(trained_dir / "best.pt")
    reference = load_model(trained_dir / "best.pt")              # checkpoints load too
    for k, v in reference.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)
    obj = MapsDataset(cache, "val", augment=False).batch(np.array([0])).obj[0]
    a = model.sample(obj, 4, generator=torch.Generator().manual_seed(0))
    b = reference.sample(obj, 4, generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(x, y) for x, y in zip(a[:3], b[:3]))
    assert path.stat().st_size < (trained_dir / "best.pt").stat().st_size
    half = load_model(export_model(ckpt, tmp_path / "half.pt", half=True))
    assert (tmp_path / "half.pt").stat().st_size < path.stat().st_size
    c = half.sample(obj, 4, generator=torch.Generator().manual_seed(0))
    assert float((c[0] - a[0]).abs().max()) < 0.05


def test_a_latent_bank_is_stored_with_the_model_and_sampled_from(tmp_path, trained_dir, cache):
    """With the training maps' posterior codes in the file, samples decode those codes (plus
    their posterior noise), not the prior's; the same seed gives the same samples."""
    from cgen_tool.learn.cvae import CODES

    model = load_model(trained_dir / "best.pt")
    bank = encode_latent_bank(model, cache)
    assert bank.mean.shape == (len(cache.indices("train")), len(CODES), model.config.latent)
    assert bool((bank.std > 0).all()) and bool(torch.isfinite(bank.mean).all())
    banked = load_model(export_model(trained_dir / "best.pt", tmp_path / "banked.pt", latent_bank=bank))
    torch.testing.assert_close(banked.latent_bank.mean, bank.mean, atol=2e-3, rtol=2e-3)   # kept in float16
    assert load_model(export_model(trained_dir / "best.pt", tmp_path / "plain.pt")).latent_bank is None
    obj = MapsDataset(cache, "val", augment=False).batch(np.array([0])).obj[0]
    *maps, latents = banked.sample(obj, 64, generator=torch.Generator().manual_seed(0))
    mean, std = banked.latent_bank.mean, banked.latent_bank.std
    for i, code in enumerate(CODES):   # each code within a few posterior stds of one bank row, the same row for all three
        gap = ((latents[code][:, None] - mean[None, :, i]) / std[None, :, i]).abs().amax(-1)   # [64, K]
        if i == 0:
            rows = gap.argmin(1)
        assert bool((gap[torch.arange(64), rows] < 6.0).all())
    prior = model.sample(obj, 64, generator=torch.Generator().manual_seed(0))[3]
    assert not torch.allclose(prior["contact"], latents["contact"])
    again = banked.sample(obj, 64, generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(a, b) for a, b in zip(maps, again[:3]))
    shared = banked.sample(obj, 8, generator=torch.Generator().manual_seed(1), lock="contact")[3]
    assert torch.equal(shared["contact"], shared["contact"][:1].expand(8, -1))
    assert not torch.equal(shared["part"], shared["part"][:1].expand(8, -1))
    payload = torch.load(tmp_path / "banked.pt", weights_only=True)
    for name, stored in {"short.pt": {"mean": torch.zeros(3, 3, 5), "std": torch.ones(3, 3, 5)},
                         "nan.pt": {"mean": torch.full_like(bank.mean, float("nan")), "std": bank.std},
                         "junk.pt": {"mean": "zeros"}}.items():
        torch.save({**payload, "latent_bank": stored}, tmp_path / name)
        with pytest.raises(CgenError, match=f"{name}: bad latent bank"):
            load_model(tmp_path / name)


def test_bad_model_files_are_one_line_errors(tmp_path, trained_dir):
    good = export_model(trained_dir / "last.pt", tmp_path / "model.pt").read_bytes()
    cases = {"truncated.pt": good[: len(good) // 2], "garbage.pt": b"\x00\x01garbage" * 50,
             "text.pt": b'{"format": "json"}'}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    torch.save({"format": "something-else"}, tmp_path / "foreign.pt")
    torch.save({"format": "cgen-tool/cvae-model", "version": 1, "config": TINY.to_dict(),
                "state_dict": {"backbone.nothing": torch.zeros(1)}}, tmp_path / "mismatch.pt")
    for name in [*cases, "foreign.pt", "mismatch.pt", "missing.pt"]:
        with pytest.raises(CgenError) as info:
            load_model(tmp_path / name)
        message = str(info.value)
        assert "\n" not in message and name in message


# --------------------------------------------------------------------------- the command


def test_train_command(tmp_path, cache_file):
    runner = CliRunner()
    args = ["--data", str(cache_file), "--out", str(tmp_path / "run"), "--batch-size", "8", "--model", "tiny",
            "--no-progress", "--threads", "1"]
    first = runner.invoke(cli, ["train", *args, "--epochs", "1"])
    assert first.exit_code == 0, first.output
    assert (tmp_path / "run" / "last.pt").is_file() and (tmp_path / "run" / "best.pt").is_file()
    second = runner.invoke(cli, ["train", *args, "--epochs", "2", "--export", str(tmp_path / "model.pt")])
    assert second.exit_code == 0, second.output
    assert "resuming" in second.output and "epoch 2/2" in second.output
    assert load_model(tmp_path / "model.pt").metadata["epoch"] >= 1
    assert load_model(tmp_path / "model.pt").latent_bank is None
    banked = runner.invoke(cli, ["train", *args, "--epochs", "2", "--export", str(tmp_path / "banked.pt"),
                                 "--latent-bank"])     # a finished run: nothing trained, the same weights exported
    assert banked.exit_code == 0, banked.output
    trains = len(MapsCache.load(cache_file).indices("train"))
    assert f"with the codes of {trains} training maps" in banked.output
    assert len(load_model(tmp_path / "banked.pt").latent_bank.mean) == trains
    alone = runner.invoke(cli, ["train", *args, "--epochs", "2", "--latent-bank"])
    assert isinstance(alone.exception, CgenError) and "give --export too" in str(alone.exception)
    missing = runner.invoke(cli, ["train", "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "x")])
    assert isinstance(missing.exception, CgenError) and "not found" in str(missing.exception)


def test_a_fine_tuning_run_starts_from_the_models_weights(tmp_path, trained_dir, cache):
    """``init``: the first epoch of a fresh run starts where the model file left off (its
    validation loss, not a fresh network's), and a config that differs is refused."""
    path = export_model(trained_dir / "best.pt", tmp_path / "model.pt")
    scratch = run(cache, tmp_path / "scratch", 1, lr=1e-9, config=None, init=None)
    tuned = run(cache, tmp_path / "tuned", 1, lr=1e-9, config=None, init=path)
    best = load_checkpoint(trained_dir / "best.pt")["best_val"]
    assert tuned["history"][0]["val"]["total"] == pytest.approx(best, rel=0.05)   # batch norm statistics move
    assert scratch["history"][0]["val"]["total"] > 1.2 * best
    with pytest.raises(CgenError, match="config differs"):
        run(cache, tmp_path / "other", 1, config=CVAEConfig(), init=path)


def test_a_one_hand_model_starts_a_two_hand_run(tmp_path, trained_dir, cache):
    """``init`` with a 16-label model on a 32-label cache widens it (:func:`two_hand_model`):
    the run trains a 32-label model whose first epoch is far better than a fresh one's."""
    from dataclasses import replace

    path = export_model(trained_dir / "best.pt", tmp_path / "model.pt")
    left = np.arange(len(cache)) % 2 == 1                  # every other example: the left hand's maps
    two = replace(cache, part=np.where(left[:, None], cache.part + 16, cache.part), n_parts=32)
    scratch = run(two, tmp_path / "scratch", 1, lr=1e-9, config=None, init=None)
    tuned = run(two, tmp_path / "tuned", 1, lr=1e-9, config=None, init=path)
    assert load_model(tuned["last"]).config.n_parts == 32
    assert tuned["history"][0]["val"]["total"] < 0.8 * scratch["history"][0]["val"]["total"]
