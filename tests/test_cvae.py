"""PointNet++ building blocks and the sequential CVAE: shapes, neighbourhoods, loss, sampling, locking."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from cgen_tool.learn.cvae import CODES, ContactGenCVAE, CVAEConfig, kl_normal, parameter_count, two_hand_model
from cgen_tool.core.sampling import _fps_torch, farthest_point_sample
from cgen_tool.learn.pointnet2 import (FeaturePropagation, PointNet2SSG, SetAbstraction, _ball_query_dense,
                                 ball_query, index_points, knn, square_distance,
                                 three_nn_interpolate)
from cgen_tool.learn.training import MapsDataset, synthetic_cache

pytestmark = pytest.mark.usefixtures("one_thread")


def sphere_points(b: int, n: int, seed: int = 0, radius: float = 0.05) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(b, n, 3, generator=g)
    return radius * v / v.norm(dim=-1, keepdim=True)


def min_pairwise(x: torch.Tensor) -> float:
    d = torch.cdist(x, x)
    d.fill_diagonal_(float("inf"))
    return float(d.min())


# --------------------------------------------------------------------------- neighbourhoods


def test_fps_spreads_points_better_than_random_subsets():
    xyz = sphere_points(2, 512)
    idx = farthest_point_sample(xyz, 64)
    assert idx.shape == (2, 64) and idx.dtype == torch.int64
    g = torch.Generator().manual_seed(1)
    for b in range(2):
        assert idx[b, 0] == 0                                   # deterministic start
        assert len(set(idx[b].tolist())) == 64                 # no repeats
        fps_spread = min_pairwise(xyz[b, idx[b]])
        random_best = max(min_pairwise(xyz[b, torch.randperm(512, generator=g)[:64]]) for _ in range(20))
        assert fps_spread > 1.5 * random_best


def test_fps_is_deterministic_rotation_invariant_and_matches_the_torch_path():
    xyz = sphere_points(3, 300, seed=2)
    a = farthest_point_sample(xyz, 50, start=7)
    assert torch.equal(a, farthest_point_sample(xyz, 50, start=7))
    assert (a[:, 0] == 7).all()
    assert torch.equal(a, _fps_torch(xyz, 50, 7))               # the GPU code path, run on the CPU
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(3)))
    assert torch.equal(a, farthest_point_sample(xyz @ q.T, 50, start=7))
    # each next point is the farthest from those already chosen
    chosen = xyz[0, a[0, :10]]
    nxt = torch.cdist(xyz[0], chosen).min(1).values.argmax()
    assert nxt == a[0, 10]


def test_ball_query_respects_radius_and_pads_with_first_neighbour():
    xyz = sphere_points(2, 400, seed=4)
    centres_idx = farthest_point_sample(xyz, 32)
    centres = index_points(xyz, centres_idx)
    radius, k = 0.02, 16
    idx = ball_query(radius, k, xyz, centres)
    assert idx.shape == (2, 32, k) and idx.dtype == torch.int64
    d = (index_points(xyz, idx) - centres.unsqueeze(2)).norm(dim=-1)
    assert float(d.max()) <= radius + 1e-6
    assert torch.equal(idx[..., 0], centres_idx)                # the centroid is its own nearest point
    full = torch.cdist(centres, xyz)                            # brute force: how many are in each ball
    inside = (full <= radius).sum(-1)
    for b in range(2):
        for s in range(32):
            got = idx[b, s].tolist()
            n_in = min(int(inside[b, s]), k)
            assert len(set(got)) == n_in
            assert all(j == got[0] for j in got[n_in:])         # padding repeats the first neighbour
            assert set(got) <= set(torch.nonzero(full[b, s] <= radius).flatten().tolist())
    dense = _ball_query_dense(radius, k, xyz, centres)          # the GPU code path agrees
    assert torch.equal(dense.sort(-1).values, idx.sort(-1).values)


def test_ball_query_more_samples_than_points_and_empty_balls():
    xyz = sphere_points(1, 10, seed=5)
    idx = ball_query(1.0, 16, xyz, xyz[:, :3])
    assert idx.shape == (1, 3, 16) and len(set(idx[0, 0].tolist())) == 10
    far = torch.full((1, 1, 3), 1.0)                            # nothing within 1 cm of this centroid
    idx = ball_query(0.01, 4, xyz, far)
    nearest = torch.cdist(far, xyz).argmin()
    assert (idx == nearest).all()


def test_knn_and_three_nn_interpolation():
    dense, sparse = sphere_points(2, 200, seed=6), sphere_points(2, 40, seed=7)
    dist, idx = knn(sparse, dense, 3)
    ref_d, ref_i = torch.cdist(dense, sparse).topk(3, dim=-1, largest=False)
    assert torch.equal(idx, ref_i) and torch.allclose(dist, ref_d, atol=1e-6)
    ones = torch.ones(2, 40, 5)
    assert torch.allclose(three_nn_interpolate(dense, sparse, ones), torch.ones(2, 200, 5))
    feats = torch.randn(2, 40, 4)
    out = three_nn_interpolate(sparse, sparse, feats)            # dense points on sparse ones: copy
    assert torch.allclose(out, feats, atol=1e-4)
    glob = torch.randn(2, 1, 7)
    assert torch.equal(three_nn_interpolate(dense, sparse[:, :1], glob), glob.expand(2, 200, 7))


def test_set_abstraction_first_layer_equals_concatenated_input():
    """Projecting features before grouping is the same linear map as PointNet++'s concatenation."""
    torch.manual_seed(0)
    sa = SetAbstraction(npoint=16, radius=0.03, nsample=8, in_channels=5, widths=(12, 10), norm="none")
    xyz, feats = sphere_points(2, 100, seed=8), torch.randn(2, 100, 5)
    new_xyz, out, centroids = sa(xyz, feats)
    assert new_xyz.shape == (2, 16, 3) and out.shape == (2, 16, 10) and centroids.shape == (2, 16)
    group = ball_query(0.03, 8, xyz, new_xyz)
    grouped = torch.cat([(index_points(xyz, group) - new_xyz.unsqueeze(2)) / 0.03, index_points(feats, group)], -1)
    w = torch.cat([sa.offset_proj.weight, sa.feature_proj.weight], 1)
    ref = sa.head(grouped @ w.T + sa.offset_proj.bias).max(dim=2).values
    assert torch.allclose(out, ref, atol=1e-5)


def test_feature_propagation_first_layer_equals_interpolate_then_mlp():
    torch.manual_seed(0)
    fp = FeaturePropagation(dense_channels=4, sparse_channels=6, widths=(8, 5), norm="none")
    dense, sparse = sphere_points(2, 60, seed=9), sphere_points(2, 20, seed=10)
    fd, fs = torch.randn(2, 60, 4), torch.randn(2, 20, 6)
    out = fp(dense, sparse, fd, fs)
    assert out.shape == (2, 60, 5)
    x = torch.cat([fd, three_nn_interpolate(dense, sparse, fs)], -1)
    w = torch.cat([fp.dense_proj.weight, fp.sparse_proj.weight], 1)
    assert torch.allclose(out, fp.head(x @ w.T + fp.sparse_proj.bias), atol=1e-5)


@pytest.mark.parametrize("norm", ["batch", "group", "none"])
def test_backbone_shapes_and_gradients(norm):
    cfg = CVAEConfig.tiny()
    net = PointNet2SSG(cfg.sa, cfg.global_widths, cfg.fp, norm)
    xyz = sphere_points(2, 256, seed=11)
    obj = torch.cat([xyz, xyz / 0.05], -1).requires_grad_(True)
    per_point, glob = net(obj)
    assert per_point.shape == (2, 256, net.point_channels) and glob.shape == (2, net.global_channels)
    (per_point.sum() + glob.sum()).backward()
    assert obj.grad is not None and torch.isfinite(obj.grad).all()
    assert all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError):
        net(obj[..., :3])


def test_square_distance():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 5, 3, generator=g), torch.randn(2, 7, 3, generator=g)
    assert torch.allclose(square_distance(a, b), torch.cdist(a, b) ** 2, atol=1e-5)


# --------------------------------------------------------------------------- the CVAE


def batch_of(n_examples: int = 16, seed: int = 0):
    cache = synthetic_cache(n_examples, 256, seed=seed, val_fraction=0.0)
    return MapsDataset(cache, "train", augment=False).batch(np.arange(n_examples))


def test_default_config_is_small_and_paper_config_builds():
    model = ContactGenCVAE()
    n = parameter_count(model)
    assert 100_000 < n < 1_000_000
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    assert buffer.tell() < 4 * 2**20                            # "a few MB" in float32
    paper = ContactGenCVAE(CVAEConfig.paper())
    assert parameter_count(paper) > n
    assert paper.backbone.point_channels == 64 and paper.backbone.global_channels == 512
    cfg = CVAEConfig.paper()
    assert CVAEConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.latent == 16 and cfg.part_embedding == 64 and (cfg.lambda_p, cfg.lambda_d, cfg.lambda_kl) == (0.5, 1.0, 0.05)


def test_forward_shapes_and_loss_terms():
    torch.manual_seed(0)
    model = ContactGenCVAE(CVAEConfig.tiny())
    b = batch_of(4)
    out = model(b.obj, b.contact, b.part, b.direction, generator=torch.Generator().manual_seed(0))
    assert out["contact"].shape == (4, 256) and out["part_logits"].shape == (4, 256, 16)
    assert out["direction"].shape == (4, 256, 3) and out["kl"].shape == (4, 3)
    assert out["mu"].shape == out["logvar"].shape == out["z"].shape == (4, 3, 16)
    assert torch.allclose(out["direction"].norm(dim=-1), torch.ones(4, 256), atol=1e-5)
    terms = model.loss(out, b.contact, b.part, b.direction, kl_weight=0.0)
    assert set(terms) >= {"total", "rec", "contact", "part", "direction", "kl", "kl_contact", "kl_part", "kl_direction"}
    assert torch.isclose(terms["total"], terms["rec"])
    assert torch.isclose(terms["rec"], terms["contact"] + terms["part"] + terms["direction"])
    full = model.loss(out, b.contact, b.part, b.direction)        # default: the final KL weight 0.05
    assert torch.isclose(full["total"], full["rec"] + 0.05 * full["kl"])


def test_loss_matches_the_paper_formula():
    model = ContactGenCVAE(CVAEConfig.tiny())
    g = torch.Generator().manual_seed(1)
    c = torch.rand(2, 10, generator=g)
    p = torch.randint(0, 16, (2, 10), generator=g)
    d = torch.nn.functional.normalize(torch.randn(2, 10, 3, generator=g), dim=-1)
    out = {"contact": torch.rand(2, 10, generator=g), "part_logits": torch.randn(2, 10, 16, generator=g),
           "direction": torch.nn.functional.normalize(torch.randn(2, 10, 3, generator=g), dim=-1),
           "kl": torch.rand(2, 3, generator=g)}
    terms = model.loss(out, c, p, d, kl_weight=0.02)
    w = c + 0.1
    ce = -torch.log_softmax(out["part_logits"], -1).gather(-1, p[..., None])[..., 0]
    cos = (out["direction"] * d).sum(-1)
    per_point = w * ((c - out["contact"]).abs() + 0.5 * ce + 1.0 * (1 - cos))
    expect = per_point.sum(1).mean() + 0.02 * out["kl"].sum(1).mean()
    assert torch.isclose(terms["total"], expect, rtol=1e-5)
    perfect = {"contact": c, "part_logits": 50.0 * torch.nn.functional.one_hot(p, 16).float(), "direction": d,
               "kl": torch.zeros(2, 3)}
    assert float(model.loss(perfect, c, p, d)["total"]) < 1e-4
    mu, logvar = torch.zeros(3, 16), torch.zeros(3, 16)
    assert torch.allclose(kl_normal(mu, logvar), torch.zeros(3))
    assert math.isclose(float(kl_normal(torch.ones(1, 16), torch.zeros(1, 16))), 8.0, rel_tol=1e-6)


def test_teacher_forcing_uses_ground_truth_contact_and_part():
    """Changing the ground-truth part changes the direction decoder's input, not the contact path."""
    torch.manual_seed(0)
    model = ContactGenCVAE(CVAEConfig.tiny()).eval()
    b = batch_of(2)
    g = lambda: torch.Generator().manual_seed(5)
    feat = model.features(b.obj)
    z = torch.randn(2, 16, generator=g())
    d1 = model.decode_direction(feat, b.part, z)
    d2 = model.decode_direction(feat, (b.part + 1) % 16, z)
    assert not torch.allclose(d1, d2)
    p1 = model.decode_part(feat, b.contact, z)
    p2 = model.decode_part(feat, 1 - b.contact, z)
    assert not torch.allclose(p1, p2)


@pytest.fixture(scope="module")
def trained():
    """The tiny model fitted for 300 steps on the synthetic set, whose contact side is a
    hidden factor the contact code has to carry. Returns (model, loss curve, an object)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cache = synthetic_cache(32, 256, seed=0, val_fraction=0.0)
    data = MapsDataset(cache, "train", augment=False)
    model = ContactGenCVAE(CVAEConfig.tiny())
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    curve = []
    for step in range(300):
        b = data.batch(torch.randperm(len(data), generator=g)[:16].numpy(), g)
        out = model(b.obj, b.contact, b.part, b.direction, generator=g)
        terms = model.loss(out, b.contact, b.part, b.direction, kl_weight=0.05 * min(1.0, step / 100))
        optimiser.zero_grad()
        terms["total"].backward()
        optimiser.step()
        curve.append(float(terms["rec"].detach()))
    return model.eval(), curve, data.batch(np.array([0])).obj[0]


def test_synthetic_set_is_overfit_quickly(trained):
    _, curve, _ = trained
    start, end = np.mean(curve[:5]), np.mean(curve[-10:])
    assert end < 0.5 * start, (start, end)


def test_sampling_ranges_and_determinism(trained):
    model, _, obj = trained
    contact, part, direction, latents = model.sample(obj, 8, generator=torch.Generator().manual_seed(0))
    assert contact.shape == (8, 256) and part.shape == (8, 256) and direction.shape == (8, 256, 3)
    assert float(contact.min()) >= 0.0 and float(contact.max()) <= 1.0
    assert part.dtype == torch.int64 and int(part.min()) >= 0 and int(part.max()) <= 15
    assert torch.allclose(direction.norm(dim=-1), torch.ones(8, 256), atol=1e-5)
    assert set(latents) == set(CODES) and all(v.shape == (8, 16) for v in latents.values())
    again = model.sample(obj[None], 8, generator=torch.Generator().manual_seed(0))
    assert torch.equal(contact, again[0]) and torch.equal(part, again[1]) and torch.equal(direction, again[2])
    assert model.training is False
    with pytest.raises(ValueError):
        model.sample(obj, 2, lock="part")


def test_locking_the_contact_code(trained):
    model, _, obj = trained
    g = torch.Generator().manual_seed(1)
    free_c, free_p, free_d, _ = model.sample(obj, 8, generator=g)
    c, p, d, latents = model.sample(obj, 8, generator=g, lock="contact")
    # the contact decoder sees only the object and z_c: one shared code, one contact map.
    # Equal up to rounding, not bit for bit: CPU matmul kernels may round rows of a batch,
    # or batches of different sizes, differently.
    assert torch.allclose(c, c[:1].expand_as(c), atol=1e-6)
    assert torch.equal(latents["contact"], latents["contact"][:1].expand(8, 16))
    assert float(free_c.std(0).mean()) > 0.02                     # the free contact maps do vary
    assert float(c.std(0).mean()) < 1e-6
    # the later maps still vary with their own codes
    assert not torch.equal(p, p[:1].expand_as(p))
    assert not torch.equal(d, d[:1].expand_as(d))
    assert not torch.equal(latents["part"], latents["part"][:1].expand(8, 16))
    # reusing a code reproduces its contact map
    again, *_ = model.sample(obj, 3, generator=g, lock="contact", locked_latents={"contact": latents["contact"][0]})
    assert torch.allclose(again, c[:3], atol=1e-6)


def test_locking_contact_and_part_codes(trained):
    model, _, obj = trained
    g = torch.Generator().manual_seed(2)
    c, p, d, latents = model.sample(obj, 8, generator=g, lock="contact+part")
    assert torch.allclose(c, c[:1].expand_as(c), atol=1e-6) and torch.equal(p, p[:1].expand_as(p))
    assert not torch.equal(d, d[:1].expand_as(d))                 # only the direction code is fresh
    free = model.sample(obj, 8, generator=g, lock="contact", locked_latents=latents)[2]
    spread_free = float((free - free.mean(0)).norm(dim=-1).mean())
    spread_locked = float((d - d.mean(0)).norm(dim=-1).mean())
    assert spread_locked <= spread_free + 1e-6
    with pytest.raises(ValueError):
        model.sample(obj, 4, lock="contact", locked_latents={"contact": torch.zeros(3, 16)})


def test_two_hand_model_starts_as_the_one_hand_model_for_either_hand():
    torch.manual_seed(3)
    one = ContactGenCVAE(CVAEConfig.tiny()).eval()
    two = two_hand_model(one)
    assert two.config.n_parts == 32 and one.config.n_parts == 16
    obj = batch_of(1).obj
    latents = {code: torch.randn(2, 16, generator=torch.Generator().manual_seed(k)) for k, code in enumerate(CODES)}
    with torch.no_grad():
        feat = one.features(obj).expand(2, -1, -1)
        contact = one.decode_contact(feat, latents["contact"])
        assert torch.equal(contact, two.decode_contact(feat, latents["contact"]))
        p_one = one.decode_part(feat, contact, latents["part"]).softmax(-1)
        p_two = two.decode_part(feat, contact, latents["part"]).softmax(-1)
        assert torch.allclose(p_two[..., :16] + p_two[..., 16:], p_one, atol=1e-6)
        assert torch.allclose(p_two[..., :16], p_two[..., 16:])     # either hand, evenly
        part = p_one.argmax(-1)
        d_one = one.decode_direction(feat, part, latents["direction"])
        assert torch.allclose(two.decode_direction(feat, part + 16, latents["direction"]), d_one, atol=1e-6)
    with pytest.raises(ValueError, match="16-label"):
        two_hand_model(two)
