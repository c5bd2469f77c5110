"""Benchmark: a 300-frame two-hand capture imported (MANO-free), cleaned up and exported.

    python bench/sequence_cleanup.py [--frames 300] [--work data/cleanup_bench]

Makes a capture of hands that press into each other (three clips from
``tests/two_hand_clips.py``: the backs of the hands, palms with curled fingers, flat palms)
and writes its 42 joints a frame in InterHand2.6M's layout, then times, each as a CLI run:

1. ``interhand-import`` (the built-in hand fitted to the joints),
2. ``sequence --stage`` (the export alone: the reference measured in the same run),
3. ``sequence --clean-up --out --stage`` (clean-up and export).

It prints the times, the ratio of 3 to 2, the total of 1 and 3 against the issue's 2 minutes,
and, on the full hand meshes, what the clean-up changed: shared volume per two-hand frame
(cm³), deepest vertex (mm), frames touching (within 2 mm) before and still after, and the
mean keypoint acceleration (m/s²).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from two_hand_clips import pressed_hands, write_interhand_joints  # noqa: E402

from cgen_tool.core.sequence import HandTrack, TwoHandSequence, read_sequence  # noqa: E402
from cgen_tool.hand.model import HandModel, hands_by_side  # noqa: E402
from cgen_tool.measure.metrics import hand_hand_penetration, keypoint_acceleration  # noqa: E402
from cgen_tool.measure.touch import skinned_tracks  # noqa: E402

TARGET_S = 120.0


def joined(clips: list[TwoHandSequence]) -> TwoHandSequence:
    """One sequence of the clips one after the other (the same hands in each)."""
    tracks = {side: HandTrack(*(np.concatenate([getattr(c.tracks[side], name) for c in clips])
                                for name in ("pose", "shape", "trans", "present")))
              for side in clips[0].tracks}
    return TwoHandSequence(clips[0].fps, tracks, "bench: pressed hands")


def posed(clip: TwoHandSequence, hand_for) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {side: (p.vertices.double().numpy(), p.keypoints.double().numpy())
            for side, p in skinned_tracks(clip, hand_for).items()}


def timed(*args: str) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cgen_tool.app.cli", *args], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def measures(clip: TwoHandSequence, hand_for) -> dict[str, np.ndarray | float]:
    meshes = posed(clip, hand_for)
    faces = {side: hand_for(side).faces.numpy() for side in meshes}
    both = np.flatnonzero(clip.tracks["right"].present & clip.tracks["left"].present)
    pairs = [hand_hand_penetration(meshes["right"][0][f], faces["right"], meshes["left"][0][f], faces["left"])
             for f in both]
    return {"volume": np.array([p.volume_cm3 for p in pairs]), "depth": np.array([p.depth_mm for p in pairs]),
            "touching": np.array([p.touching() for p in pairs]),
            "acceleration": float(np.mean([keypoint_acceleration(meshes[s][1], clip.fps, clip.tracks[s].present)
                                           for s in meshes]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--work", type=Path, default=ROOT / "data" / "cleanup_bench")
    parser.add_argument("--sheet", type=Path, default=None, help="also draw frames before and after (.png)")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    hand_for = hands_by_side(HandModel.builtin("right"))
    third = args.frames // 3
    clip = joined([pressed_hands(third, 10.0, facing="backs", seed=1),
                   pressed_hands(third, 12.0, curl=0.4, seed=2),
                   pressed_hands(args.frames - 2 * third, 20.0, curl=0.2, twist_deg=-8.0, seed=3)])
    write_interhand_joints(clip, hand_for, args.work / "annotations")

    w = args.work
    t_import = timed("interhand-import", str(w / "annotations"), "--split", "val", "--capture", "0",
                     "--out", str(w / "imported.npz"))
    t_export = timed("sequence", str(w / "imported.npz"), "--stage", str(w / "imported.usdc"))
    t_clean = timed("sequence", str(w / "imported.npz"), "--clean-up", "--out", str(w / "cleaned.npz"),
                    "--stage", str(w / "cleaned.usdc"))
    print(f"{args.frames} frames: import {t_import:.1f} s, export alone {t_export:.1f} s, "
          f"clean-up and export {t_clean:.1f} s (ratio to the export alone {t_clean / t_export:.1f})")
    total = t_import + t_clean
    print(f"import + clean-up + export: {total:.1f} s, {total / TARGET_S:.2f} of the {TARGET_S:.0f} s target")

    before = measures(read_sequence(w / "imported.npz"), hand_for)
    after = measures(read_sequence(w / "cleaned.npz"), hand_for)
    kept = int((before["touching"] & after["touching"]).sum())
    print(f"two-hand frames: {len(before['volume'])}")
    print(f"shared volume per frame: {before['volume'].mean():.3f} -> {after['volume'].mean():.3f} cm3 "
          f"(max {before['volume'].max():.2f} -> {after['volume'].max():.2f})")
    print(f"deepest vertex: mean {before['depth'].mean():.2f} -> {after['depth'].mean():.2f} mm, "
          f"max {before['depth'].max():.1f} -> {after['depth'].max():.1f} mm")
    print(f"touching: {int(before['touching'].sum())} frames before, {kept} of them still after "
          f"({kept / max(1, before['touching'].sum()):.0%})")
    print(f"mean keypoint acceleration: {before['acceleration']:.2f} -> {after['acceleration']:.2f} m/s2")
    if args.sheet is not None:
        from cgen_tool.render.scene import contact_sheet, write_png
        from cgen_tool.render.sequence_preview import sequence_images

        deepest = [int(third * k + np.argmax(before["depth"][third * k:third * (k + 1)])) for k in range(3)]
        clips = [read_sequence(w / name) for name in ("imported.npz", "cleaned.npz")]
        images = [image for clip in clips for image in sequence_images(clip, hand_for, deepest)]
        labels = [f"{kind} frame {f}" for kind in ("imported", "cleaned") for f in deepest]
        write_png(args.sheet, contact_sheet(images, columns=3, labels=labels))
        print(f"wrote {args.sheet}")


if __name__ == "__main__":
    main()
