"""Benchmark: memory of reading one capture from a split's joint_3d.json of a few hundred MB.

    python bench/interhand_memory.py [--megabytes 200] [--work data/interhand_bench]

Writes a synthetic ``InterHand2.6M_train_joint_3d.json`` of about ``--megabytes`` MB in the
dataset's layout (many captures of 42 joints a frame) once, then, each in a fresh process,
reads one capture the way ``interhand-import`` does (streamed) and the way a plain
``json.load`` would, and prints each one's peak resident memory and time, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAME = {"world_coord": [[123.456789, -45.678901, 987.654321]] * 42, "joint_valid": [[1]] * 42,
         "hand_type": "interacting", "hand_type_valid": 1}

PROBE = """
import json, resource, sys, time
from pathlib import Path
start = time.perf_counter()
if sys.argv[1] == "streamed":
    from cgen_tool.synth.interhand import read_joints
    indices, _, _ = read_joints(Path(sys.argv[2]), "train", sys.argv[3])
    frames = len(indices)
else:
    with open(Path(sys.argv[2]) / "train" / "InterHand2.6M_train_joint_3d.json") as handle:
        frames = len(json.load(handle)[sys.argv[3]])
print(frames, time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--megabytes", type=float, default=200.0)
    parser.add_argument("--work", type=Path, default=ROOT / "data" / "interhand_bench")
    args = parser.parse_args()
    path = args.work / "train" / "InterHand2.6M_train_joint_3d.json"
    frame_bytes = len(json.dumps(FRAME)) + 8
    frames_per_capture = 2000
    captures = max(2, int(args.megabytes * 1e6 / (frame_bytes * frames_per_capture)))
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as handle:       # written piece by piece: the writer needs no big memory either
            handle.write("{")
            for c in range(captures):
                handle.write(("," if c else "") + json.dumps(str(c)) + ":{")
                handle.write(",".join(f'"{k}":' + json.dumps(FRAME) for k in range(frames_per_capture)))
                handle.write("}")
            handle.write("}")
    size_mb = path.stat().st_size / 1e6
    wanted = str(captures // 2)
    print(f"{path.name}: {size_mb:.0f} MB, {captures} captures of {frames_per_capture} frames; reading capture {wanted}")
    results = {}
    for how in ("streamed", "json.load"):
        out = subprocess.run([sys.executable, "-c", PROBE, how, str(args.work), wanted], capture_output=True,
                             text=True, check=True).stdout.split()
        results[how] = (int(out[0]), float(out[1]), float(out[2]))
        print(f"{how:>10}: {results[how][0]} frames in {results[how][1]:.1f} s, peak memory {results[how][2]:.0f} MB")
    print(f"peak memory, streamed / json.load: {results['streamed'][2] / results['json.load'][2]:.2f}")


if __name__ == "__main__":
    main()
