"""Benchmark: do a two-hand model's sampled maps give each hand its own place on the object?

    python bench/pair_maps.py [--model model/contactgen_two.pt] [--objects 14] [--maps 60] \
        [--reference data/synth_two_val] [--prior]

For one held-out object of each of the first ``--objects`` two-hand families (as
``bench/two_hands.py`` picks them), ``--maps`` maps are sampled as ``generate --side two``
samples them, and each map's contact (the points above 0.1) is split in two by a
contact-weighted 2-means:

- ``apart``: how far the right hand's share of one half is from its share of the other
  (1: each half is one hand's; 0: both hands mixed evenly over both halves);
- ``cm``: how far apart the halves' centres lie.

It prints each object's medians over its maps, beside the same for the synthesised pairs of
that object (``--reference``, a ``synth --hands two --objects two_val`` folder; each pair's
maps as the solver measures them: a point belongs to the hand it is closer to), and with
``--prior`` for the model's N(0, I) prior, its latent bank set aside (docs/architecture.md,
"Two hands").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from two_hands import held_out  # noqa: E402

from cgen_tool.contact.solver import ContactSolver  # noqa: E402
from cgen_tool.core.hand_layout import NUM_JOINTS  # noqa: E402
from cgen_tool.generation.pipeline import default_model_path, load_generator, object_points, sample_maps  # noqa: E402
from cgen_tool.hand.model import HandModel  # noqa: E402
from cgen_tool.objects.library import build_object  # noqa: E402
from cgen_tool.synth import store as dataset  # noqa: E402

TOUCHING = 0.1   # contact above which a point counts


def halves(points: np.ndarray, contact: np.ndarray, right: np.ndarray, iterations: int = 10) -> tuple[float, float]:
    """(apart, cm) of one map: ``points [N, 3]`` metres, ``contact [N]``, ``right [N]`` bool
    (the point is the right hand's); NaN for a map with fewer than 10 touching points."""
    touching = contact > TOUCHING
    p, w, r = points[touching], contact[touching], right[touching]
    if len(p) < 10:
        return float("nan"), float("nan")
    a = p[np.argmax(np.linalg.norm(p - p.mean(0), axis=1))]   # start from the two points farthest apart
    b = p[np.argmax(np.linalg.norm(p - a, axis=1))]
    for _ in range(iterations):
        second = np.linalg.norm(p - a, axis=1) > np.linalg.norm(p - b, axis=1)
        if second.all() or not second.any():
            break
        a, b = (np.average(p[m], axis=0, weights=w[m]) for m in (~second, second))
    shares = [w[m & r].sum() / max(w[m].sum(), 1e-12) for m in (~second, second)]
    return abs(shares[0] - shares[1]), float(np.linalg.norm(a - b) * 100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path("two"))
    parser.add_argument("--objects", type=int, default=14)
    parser.add_argument("--maps", type=int, default=60, help="maps sampled per object [60: as 20 pairs solve]")
    parser.add_argument("--reference", type=Path, default=ROOT / "data" / "synth_two_val")
    parser.add_argument("--prior", action="store_true", help="also the N(0, I) prior's maps")
    args = parser.parse_args()
    torch.set_num_threads(2)

    model = load_generator(args.model)
    bank = model.latent_bank
    solver = ContactSolver(HandModel.builtin("right"))
    reference = ({name: pairs for name, _, pairs in dataset.object_pairs(args.reference, 20)}
                 if args.reference.exists() else {})
    columns = (["bank" if bank is not None else "model"] + (["prior"] if args.prior and bank is not None else [])
               + (["synthesised"] if reference else []))
    print(f"{'object':>28} " + " ".join(f"{c + ' apart':>17} {c + ' cm':>14}" for c in columns))
    for spec in held_out(args.objects):
        points, normals, centre = object_points(build_object(spec), 0)
        figures = []
        for column in columns:
            if column == "synthesised":
                measured = []
                for right, left in reference.get(spec.name, []):
                    on_right, on_left = (np.asarray(solver.maps_of(g, points, normals).contact) for g in (right, left))
                    measured.append(halves(points, np.maximum(on_right, on_left), on_right >= on_left))
            else:
                model.latent_bank = bank if column != "prior" else None
                maps = sample_maps(model, (points - centre).astype(np.float32), normals.astype(np.float32),
                                   args.maps, 0)
                measured = [halves(points, np.asarray(m.contact), np.asarray(m.part) < NUM_JOINTS) for m in maps]
            figures += list(np.nanmedian(np.array(measured), axis=0)) if measured else [np.nan, np.nan]
        print(f"{spec.name:>28} " + " ".join(f"{v:17.2f} {c:14.1f}" for v, c in zip(figures[::2], figures[1::2])),
              flush=True)


if __name__ == "__main__":
    main()
