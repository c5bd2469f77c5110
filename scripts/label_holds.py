"""Label synthesised training grasps with how they hold in every direction, resumably.

    python scripts/label_holds.py [--checkpoint checkpoints/synth-train] [--labels checkpoints/hold-labels] \
        [--workers 2] [--limit N]

Each grasp of each finished object of the synthesis checkpoint gets the six drops of
:mod:`cgen_tool.synth.hold_labels` (35 steps along each hold direction, about 0.6 s a grasp on
one core), written to ``--labels`` as shards every 25 objects: an interrupted run, or one
stopped by ``--limit``, resumes where it stopped. The 23k training grasps take about 2.6 h on 2
cores. It prints, at the end, the share of labelled grasps that moved less than the hold
limit in all six drops, by object family.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cgen_tool.core.errors import CgenError  # noqa: E402
from cgen_tool.measure.physics import HOLD_LIMIT_CM  # noqa: E402
from cgen_tool.synth.hold_labels import label_checkpoint, read_labels  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "synth-train",
                        help="synthesis checkpoint folder (part-*.npz) [checkpoints/synth-train]")
    parser.add_argument("--labels", type=Path, default=ROOT / "checkpoints" / "hold-labels",
                        help="where the label shards go [checkpoints/hold-labels]")
    parser.add_argument("--workers", type=int, default=2, help="objects labelled at once [2]")
    parser.add_argument("--limit", type=int, default=None, help="label at most this many more objects")
    args = parser.parse_args()
    try:
        with tqdm(desc="label", unit="object", dynamic_ncols=True) as bar:
            count = label_checkpoint(args.checkpoint, args.labels, args.workers, limit=args.limit,
                                     on_object=lambda name: bar.update(1))
        labels = read_labels(args.labels)
    except CgenError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"labelled {count} objects now, {len(labels)} in all")
    families: dict[str, list[float]] = {}
    for name, drops in labels.items():
        families.setdefault(name.split("/")[0], []).extend((drops < HOLD_LIMIT_CM).all(1))
    for family, held in sorted(families.items()):
        print(f"  {family:<12} {len(held):>6} grasps, {np.mean(held):.0%} moved under {HOLD_LIMIT_CM:g} cm "
              "in all six drops")
    return 0


if __name__ == "__main__":
    sys.exit(main())
