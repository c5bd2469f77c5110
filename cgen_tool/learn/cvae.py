"""ContactGen's sequential CVAE: object points -> contact, part and direction maps.

The joint distribution of the representation F = (C, P, D) given the object O is
factorised as ``p(D | P, O) p(P | C, O) p(C | O)`` (paper, Sec. 4). One latent code of
size 16 controls each factor:

    backbone    PointNet++ SSG on O = [xyz, normal]   -> per-point features f [B, N, F]
    encoders    q(z_c | f, C)        q(z_p | f, C, P)        q(z_d | f, P, D)
                (PointNet: shared MLP, max-pool over points, MLP -> mean, log-variance)
    decoders    C^ = sigmoid G_c(f, z_c)
                P^ = softmax G_p(f, C, z_p)          (C: ground truth in training)
                D^ = normalise G_d(f, e(P), z_d)     (P: ground truth in training)

``e`` is a 64-d embedding of the 16 part labels; the part encoder and the direction
encoder and decoder read parts through it. In training the decoders are teacher-forced
(the part decoder gets the ground-truth contact, the direction decoder the ground-truth
part embedding). At inference each code is drawn from N(0, I) and the maps are decoded
in sequence, the argmax part label feeding the direction decoder. Because the contact
decoder only sees the object and ``z_c``, fixing ``z_c`` fixes the contact map exactly
while the part and direction maps still vary with their own codes: the paper's
"diversity decomposition", exposed as ``sample(..., lock="contact")``.

Loss (paper, Sec. 4, "Training"):

    L = sum_i W_i (|C_i - C^_i| + lambda_p CE(P_i, P^_i) + lambda_d (1 - cos(D_i, D^_i)))
        + lambda_KL (KL_c + KL_p + KL_d),          W_i = C_i + delta

with lambda_p = 0.5, lambda_d = 1 and lambda_KL annealed from 0 to 0.05 (the annealing
schedule lives in :mod:`cgen_tool.learn.training`). The paper does not give delta; 0.1 is used
here. The per-point terms are summed over the points of an example and, like the KL
terms (summed over latent dimensions), averaged over the batch: lambda_KL then weighs
one example's KL against its whole map, as in the usual ELBO. (With a per-point mean
instead, a weight of 0.05 on the KL would make the codes collapse.) ``rec_reduction =
"mean"`` in the config switches to the per-point mean.

Sizes: :meth:`CVAEConfig.paper` reproduces the supplementary's widths (1.4 M
parameters, about 4.5 s per training step of 16 x 2048 points on 2 CPU cores); the
default :class:`CVAEConfig` is a CPU-sized version (0.29 M parameters, a 1.2 MB float32
state dict, about 0.5 s per step): SA groups of 16 / 32 neighbours instead of 32 / 64,
SA widths (32, 64) / (64, 128) / (128, 256), single-layer FP units (128, 128, 64),
encoders (64, 128) + head (64), decoders (128, 64). Latent size (16), part embedding
(64), per-point feature width (64) and all loss weights are the paper's.

Neighbourhood radii are in metres (2 cm and 5 cm): our objects are metric, centred
and hand-sized, not normalised. The supplementary's "0.2" and "0.4" carry no unit;
they are PointNet++'s defaults for shapes scaled to the unit sphere; read as metres,
a 0.2 m ball would hold all of a mug.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import nn

from cgen_tool.learn.pointnet2 import PointNet2SSG, SharedMLP, make_norm

N_PARTS = 16
CODES = ("contact", "part", "direction")
LOCKS = (None, "contact", "contact+part")


@dataclass(frozen=True)
class LatentBank:
    """The posterior codes of a model's training maps (``mean``, ``std`` ``[K, 3, L]``, codes in
    :data:`CODES` order): drawing a row and its noise samples the aggregate posterior, the
    codes the decoders were trained on, where the N(0, I) prior may fall in its holes. A
    two-hand model's prior samples mix the hands' labels over one blob of contact
    (docs/architecture.md, "Two hands"); codes from the bank give each hand its own place.

    >>> bank = LatentBank(torch.zeros(2, 3, 4), torch.ones(2, 3, 4))
    >>> bank.draw(5, torch.Generator().manual_seed(0)).shape
    torch.Size([5, 3, 4])
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __post_init__(self) -> None:
        if self.mean.ndim != 3 or self.mean.shape[1] != len(CODES) or self.std.shape != self.mean.shape:
            raise ValueError(f"a latent bank holds mean and std [K, {len(CODES)}, L], got "
                             f"{tuple(self.mean.shape)} and {tuple(self.std.shape)}")

    def draw(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[n, 3, L]`` codes: each a random row's mean plus its std times unit noise."""
        rows = torch.randint(len(self.mean), (n,), generator=generator)
        noise = torch.randn(n, *self.mean.shape[1:], generator=generator, dtype=self.mean.dtype)
        return self.mean[rows] + self.std[rows] * noise


@dataclass(frozen=True)
class CVAEConfig:
    """Widths and loss weights of :class:`ContactGenCVAE` (all plain values, saved with checkpoints).

    Radii are in metres: objects are centred, metric, hand-sized (2 and 5 cm cover a
    fingertip's and a finger's footprint; see the module docstring). Presets:
    ``CVAEConfig()`` (CPU, default), :meth:`paper`, :meth:`tiny` (tests).
    """

    # backbone: (npoint, radius m, nsample, widths) per local SA layer, then global SA and FP widths
    sa: tuple = ((512, 0.02, 16, (32, 64)), (128, 0.05, 32, (64, 128)))
    global_widths: tuple = (128, 256)
    fp: tuple = ((128,), (128,), (64,))
    norm: str = "batch"                  # batch | group | none (backbone and encoders)
    # encoders: shared MLP over points, max-pool, head MLP -> 2 * latent
    encoder_widths: tuple = (64, 128)
    encoder_head: tuple = (64,)
    # decoders: per-point MLP hidden widths (output layer added)
    decoder_widths: tuple = (128, 64)
    latent: int = 16
    part_embedding: int = 64
    n_parts: int = N_PARTS
    # loss (paper): W_C = C + delta; lambda_p, lambda_d; final KL weight
    delta: float = 0.1
    lambda_p: float = 0.5
    lambda_d: float = 1.0
    lambda_kl: float = 0.05
    rec_reduction: str = "sum"           # sum over points (default) or mean over points

    @classmethod
    def paper(cls) -> "CVAEConfig":
        """The supplementary's architecture: SA(512, [64, 128]) -> SA(128, [128, 256]) ->
        SA([256, 512]) -> FP(512, 256) -> FP(256, 128) -> FP(128, 64); encoders
        (64, 128, 256) + (64, 256). Group sizes (32, 64) and decoder widths are not in the
        paper: PointNet++'s defaults and a (256, 128, 64) PointNet."""
        return cls(sa=((512, 0.02, 32, (64, 128)), (128, 0.05, 64, (128, 256))),
                   global_widths=(256, 512), fp=((512, 256), (256, 128), (128, 64)),
                   encoder_widths=(64, 128, 256), encoder_head=(64, 256), decoder_widths=(256, 128, 64))

    @classmethod
    def tiny(cls) -> "CVAEConfig":
        """A very small model for tests and quick experiments (256-point clouds)."""
        return cls(sa=((64, 0.3, 8, (16, 32)), (16, 0.6, 8, (32, 32))), global_widths=(32, 64),
                   fp=((32,), (32,), (32,)), encoder_widths=(32, 32), encoder_head=(32,),
                   decoder_widths=(32, 32), part_embedding=16)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CVAEConfig":
        """Rebuild from :meth:`to_dict` output (lists from JSON/pickles become tuples)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")

        def tup(x):
            return tuple(tup(v) for v in x) if isinstance(x, (list, tuple)) else x

        return cls(**{k: tup(v) for k, v in data.items()})


class JoinedLinear(nn.Module):
    """A linear layer on ``concat([feat, maps, embedding(part), broadcast(z)])``, computed
    piece by piece so the concatenation is never built:
    ``W [f, m, e(p), z] + b = W_f f + W_m m + (E W_e^T)[p] + W_z z + b``.

    ``feat [B, N, F]``, ``maps [B, N, M]``, ``part [B, N]`` int64 with ``embedding`` the
    label embedding, ``z [B, L]`` (one code per example) -> ``[B, N, out]``. The label
    term is a lookup in a 16-row table and the code term is one row per example, which
    saves both the GEMM over those channels and the memory of the broadcast copies.
    """

    def __init__(self, feat: int, maps: int, embed: int, cond: int, out: int, bias: bool):
        super().__init__()
        self.feat = nn.Linear(feat, out, bias=bias)
        self.maps = nn.Linear(maps, out, bias=False) if maps else None
        self.embed = nn.Linear(embed, out, bias=False) if embed else None
        self.cond = nn.Linear(cond, out, bias=False) if cond else None

    def forward(self, feat, maps=None, part=None, embedding: nn.Embedding | None = None, z=None):
        x = self.feat(feat)
        if self.maps is not None:
            x = x + self.maps(maps)
        if self.embed is not None:
            x = x + F.embedding(part, self.embed(embedding.weight))
        if self.cond is not None:
            x = x + self.cond(z).unsqueeze(1)
        return x


class LatentEncoder(nn.Module):
    """PointNet encoder: per-point ``[feat, maps, e(part)]`` -> shared MLP -> max over points
    -> MLP -> ``(mu, logvar)`` ``[B, latent]`` (LeakyReLU 0.2, as in the supplementary)."""

    def __init__(self, feat: int, maps: int, embed: int, widths, head, latent: int, norm: str):
        super().__init__()
        self.first = JoinedLinear(feat, maps, embed, 0, widths[0], bias=norm == "none")
        self.norm = make_norm(norm, widths[0])
        self.act = nn.LeakyReLU(0.2)
        self.rest = SharedMLP(widths[0], widths[1:], norm, leaky=0.2) if len(widths) > 1 else nn.Identity()
        self.head = SharedMLP(widths[-1], (*head, 2 * latent), "none", leaky=0.2, last_act=False)

    def forward(self, feat, maps, part=None, embedding=None) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.rest(self.act(self.norm(self.first(feat, maps, part, embedding))))
        mu, logvar = self.head(x.max(dim=1).values).chunk(2, dim=-1)
        return mu, logvar.clamp(-20.0, 10.0)


class PointDecoder(nn.Module):
    """PointNet decoder without max-pool: per-point ``[feat, maps, e(part), z]`` -> ``[B, N, out]``
    (LeakyReLU 0.2, no normalisation, so a sample never depends on the rest of its batch)."""

    def __init__(self, feat: int, maps: int, embed: int, cond: int, widths, out: int):
        super().__init__()
        self.first = JoinedLinear(feat, maps, embed, cond, widths[0], bias=True)
        self.act = nn.LeakyReLU(0.2)
        self.rest = SharedMLP(widths[0], (*widths[1:], out), "none", leaky=0.2, last_act=False)

    def forward(self, feat, maps=None, part=None, embedding=None, z=None) -> torch.Tensor:
        return self.rest(self.act(self.first(feat, maps, part, embedding, z)))


def kl_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL[N(mu, exp(logvar)) || N(0, I)] summed over the latent axis: ``[B, L]`` -> ``[B]``."""
    return 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(-1)


class ContactGenCVAE(nn.Module):
    """The sequential CVAE; see the module docstring. Inputs ``obj [B, N, 6]`` (xyz + normal, metres)."""

    def __init__(self, config: CVAEConfig | None = None):
        super().__init__()
        cfg = self.config = config or CVAEConfig()
        if cfg.rec_reduction not in ("sum", "mean"):
            raise ValueError(f"rec_reduction must be 'sum' or 'mean', got {cfg.rec_reduction!r}")
        self.backbone = PointNet2SSG(cfg.sa, cfg.global_widths, cfg.fp, cfg.norm)
        f, z, e = self.backbone.point_channels, cfg.latent, cfg.part_embedding
        self.part_embed = nn.Embedding(cfg.n_parts, e)
        enc = dict(widths=cfg.encoder_widths, head=cfg.encoder_head, latent=z, norm=cfg.norm)
        self.enc_contact = LatentEncoder(f, 1, 0, **enc)            # q(z_c | O, C)
        self.enc_part = LatentEncoder(f, 1, e, **enc)               # q(z_p | O, C, P)
        self.enc_direction = LatentEncoder(f, 3, e, **enc)          # q(z_d | O, P, D)
        self.dec_contact = PointDecoder(f, 0, 0, z, cfg.decoder_widths, 1)          # G_c(z_c; O)
        self.dec_part = PointDecoder(f, 1, 0, z, cfg.decoder_widths, cfg.n_parts)   # G_p(z_p; C, O)
        self.dec_direction = PointDecoder(f, 0, e, z, cfg.decoder_widths, 3)        # G_d(z_d; P, O)
        self.latent_bank: LatentBank | None = None   # what :meth:`sample` draws codes from, if not the prior

    # ------------------------------------------------------------------ pieces

    def features(self, obj: torch.Tensor) -> torch.Tensor:
        """Per-point object features ``[B, N, F]`` from the shared backbone."""
        return self.backbone(obj)[0]

    def decode_contact(self, feat: torch.Tensor, z_c: torch.Tensor) -> torch.Tensor:
        """``feat [B, N, F]``, ``z_c [B, L]`` -> contact ``[B, N]`` in (0, 1)."""
        return torch.sigmoid(self.dec_contact(feat, z=z_c)[..., 0])

    def decode_part(self, feat: torch.Tensor, contact: torch.Tensor, z_p: torch.Tensor) -> torch.Tensor:
        """``contact [B, N]`` -> part logits ``[B, N, 16]``."""
        return self.dec_part(feat, maps=contact.unsqueeze(-1), z=z_p)

    def decode_direction(self, feat: torch.Tensor, part: torch.Tensor, z_d: torch.Tensor) -> torch.Tensor:
        """``part [B, N]`` labels -> unit directions ``[B, N, 3]`` in the part frames."""
        return F.normalize(self.dec_direction(feat, part=part, embedding=self.part_embed, z=z_d), dim=-1, eps=1e-6)

    def encode(self, feat, contact, part, direction) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Posterior parameters ``{code: (mu [B, L], logvar [B, L])}`` from the ground-truth maps."""
        c = contact.unsqueeze(-1).to(feat.dtype)
        emb = self.part_embed
        return {"contact": self.enc_contact(feat, c),
                "part": self.enc_part(feat, c, part, emb),
                "direction": self.enc_direction(feat, direction.to(feat.dtype), part, emb)}

    # ------------------------------------------------------------------ training

    def forward(self, obj: torch.Tensor, contact: torch.Tensor, part: torch.Tensor, direction: torch.Tensor,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Teacher-forced reconstruction.

        ``obj [B, N, 6]``, ``contact [B, N]`` in [0, 1], ``part [B, N]`` int64 0..15,
        ``direction [B, N, 3]`` -> dict with ``contact [B, N]``, ``part_logits [B, N, 16]``,
        ``direction [B, N, 3]``, ``kl [B, 3]`` (contact, part, direction codes), and
        ``mu`` / ``logvar`` / ``z`` ``[B, 3, L]``. ``generator`` draws the
        reparameterisation noise (default: torch's global generator).
        """
        part = part.long()
        feat = self.features(obj)
        post = self.encode(feat, contact, part, direction)
        mu = torch.stack([post[k][0] for k in CODES], 1)
        logvar = torch.stack([post[k][1] for k in CODES], 1)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + eps * (0.5 * logvar).exp()
        return {
            "contact": self.decode_contact(feat, z[:, 0]),
            "part_logits": self.decode_part(feat, contact.to(feat.dtype), z[:, 1]),
            "direction": self.decode_direction(feat, part, z[:, 2]),
            "kl": kl_normal(mu, logvar),
            "mu": mu, "logvar": logvar, "z": z,
        }

    def loss(self, out: dict[str, torch.Tensor], contact: torch.Tensor, part: torch.Tensor,
             direction: torch.Tensor, kl_weight: float | None = None) -> dict[str, torch.Tensor]:
        """The paper's loss on :meth:`forward`'s output. ``kl_weight`` defaults to the final
        ``lambda_kl``; pass the annealed value in training.

        Returns scalars: ``total``, ``rec`` and its weighted parts ``contact``, ``part``,
        ``direction`` (each already multiplied by W_C and its lambda), ``kl`` (sum of the
        three codes, unweighted) and ``kl_contact`` / ``kl_part`` / ``kl_direction``.
        """
        cfg = self.config
        kl_weight = cfg.lambda_kl if kl_weight is None else kl_weight
        contact = contact.to(out["contact"].dtype)
        w = contact + cfg.delta                                                  # [B, N]
        l_c = (contact - out["contact"]).abs()
        l_p = F.cross_entropy(out["part_logits"].transpose(1, 2), part.long(), reduction="none")
        l_d = 1.0 - (out["direction"] * F.normalize(direction.to(w.dtype), dim=-1, eps=1e-6)).sum(-1)
        per_point = {"contact": w * l_c, "part": cfg.lambda_p * w * l_p, "direction": cfg.lambda_d * w * l_d}
        reduce = (lambda t: t.sum(1).mean()) if cfg.rec_reduction == "sum" else (lambda t: t.mean())
        terms = {k: reduce(v) for k, v in per_point.items()}
        rec = terms["contact"] + terms["part"] + terms["direction"]
        kl_codes = out["kl"].mean(0)                                              # [3]
        kl = kl_codes.sum()
        result = {"total": rec + kl_weight * kl, "rec": rec, **terms, "kl": kl}
        result.update({f"kl_{k}": kl_codes[i] for i, k in enumerate(CODES)})
        return result

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def decode(self, obj: torch.Tensor, latents: dict[str, torch.Tensor]):
        """Maps from explicit codes: ``obj [N, 6] | [1, N, 6]``, ``latents {code: [n, L]}`` ->
        ``(contact [n, N], part [n, N] int64, direction [n, N, 3])``. Runs in eval mode."""
        was_training = self.training
        self.eval()
        try:
            obj = obj.unsqueeze(0) if obj.dim() == 2 else obj
            if obj.shape[0] != 1:
                raise ValueError(f"decode takes one object, got a batch of {obj.shape[0]}")
            n = latents["contact"].shape[0]
            feat = self.features(obj).expand(n, -1, -1)
            contact = self.decode_contact(feat, latents["contact"])
            part = self.decode_part(feat, contact, latents["part"]).argmax(-1)
            direction = self.decode_direction(feat, part, latents["direction"])
            return contact, part, direction
        finally:
            self.train(was_training)

    @torch.no_grad()
    def sample(self, obj: torch.Tensor, n: int, generator: torch.Generator | None = None,
               lock: str | None = None, locked_latents: dict[str, torch.Tensor] | None = None):
        """Draw ``n`` representations for one object from the prior N(0, I), or from
        :attr:`latent_bank` where the model has one (all of a sample's fresh codes from one row).

        ``obj [N, 6]`` or ``[1, N, 6]``. ``lock``: ``None`` (every code fresh for every
        sample), ``"contact"`` (one contact code shared by all samples, part and direction
        codes fresh) or ``"contact+part"`` (contact and part codes shared, direction fresh).
        The shared codes come from ``locked_latents`` (``{code: [L] | [1, L] | [n, L]}``,
        e.g. the ``latents`` of an earlier call) or, when it is ``None`` or lacks the code,
        are drawn once. Returns ``(contact [n, N] in [0, 1], part [n, N] int64 0..15,
        direction [n, N, 3] unit, latents {code: [n, L]})``.
        """
        if lock not in LOCKS:
            raise ValueError(f"lock must be one of {LOCKS}, got {lock!r}")
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        p = next(self.parameters())
        size = self.config.latent
        locked = {None: (), "contact": ("contact",), "contact+part": ("contact", "part")}[lock]
        bank = self.latent_bank
        if bank is not None:    # one row for all of a sample's fresh codes, one for the shared ones
            drawn, shared = (bank.draw(k, generator).to(dtype=p.dtype, device=p.device) for k in (n, 1))
        latents = {}
        for i, code in enumerate(CODES):
            if code in locked:
                given = (locked_latents or {}).get(code)
                if given is not None:
                    z = torch.as_tensor(given, dtype=p.dtype, device=p.device).reshape(-1, size)
                    if z.shape[0] not in (1, n):
                        raise ValueError(f"locked {code} latent has {z.shape[0]} rows, need 1 or {n}")
                    z = z[:1]     # one shared code: the first sample's when n rows are given
                elif bank is not None:
                    z = shared[:, i]
                else:
                    z = torch.randn(1, size, generator=generator, dtype=p.dtype, device=p.device)
                latents[code] = z.expand(n, size).clone()
            elif bank is not None:
                latents[code] = drawn[:, i].clone()
            else:
                latents[code] = torch.randn(n, size, generator=generator, dtype=p.dtype, device=p.device)
        contact, part, direction = self.decode(obj.to(p.dtype), latents)
        return contact, part, direction, latents


def two_hand_model(model: ContactGenCVAE) -> ContactGenCVAE:
    """A 32-label model (labels 16..31: the left hand's parts, measured mirrored) that starts
    as ``model``, a 16-label one, for either hand: the part embedding and the part decoder's
    output rows are copied for the second hand, so each part's two labels first share its
    probability evenly and its directions, and training on two-hand maps only has to learn
    which hand touches where.

    >>> two_hand_model(ContactGenCVAE(CVAEConfig.tiny())).config.n_parts
    32
    """
    if model.config.n_parts != N_PARTS:
        raise ValueError(f"two_hand_model widens a {N_PARTS}-label model, got {model.config.n_parts} labels")
    wide = ContactGenCVAE(replace(model.config, n_parts=2 * N_PARTS))
    state = model.state_dict()
    head = model.dec_part.rest.net[-1]
    twice = {"part_embed.weight": model.part_embed.weight}
    twice.update({f"dec_part.rest.net.{len(model.dec_part.rest.net) - 1}.{name}": value
                  for name, value in head.named_parameters()})
    wide.load_state_dict({k: torch.cat([v, v]) if k in twice else v for k, v in state.items()})
    wide.metadata = dict(getattr(model, "metadata", {}) or {})
    return wide.train(model.training)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
