"""Benchmark: how fast `cgen-tool --help` and every `cgen-tool COMMAND --help` answer.

    python bench/startup.py [--runs 5]

Each is run as a whole process, ``--runs`` times, against ``python -c pass`` in the same
run; prints each command's median wall time, its ratio to the bare interpreter, and its
ratio to the 0.5 s target (at most 1 meets it).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 0.5
CLI = Path(sys.executable).with_name("cgen-tool")


def median_wall(command: list[str], runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    from cgen_tool.app.registry import registry

    reference = median_wall([sys.executable, "-c", "pass"], args.runs)
    print(f"python -c pass: {reference:.3f} s")
    worst = 0.0
    for name in ["", *registry()]:
        wall = median_wall([str(CLI), *([name] if name else []), "--help"], args.runs)
        worst = max(worst, wall)
        print(f"cgen-tool {name + ' ' if name else ''}--help: {wall:.3f} s  ({wall / reference:.1f}x python, "
              f"{wall / TARGET_S:.2f} of the {TARGET_S} s target)")
    print(f"slowest: {worst:.3f} s, ratio to target {worst / TARGET_S:.2f} ({'met' if worst <= TARGET_S else 'MISSED'})")


if __name__ == "__main__":
    main()
