"""Check: the tool's results are unchanged by a change that should not change them.

    python bench/behaviour.py record   # before the change: writes bench/reference/behaviour.json
    python bench/behaviour.py check    # after it: runs the same commands and compares

Runs, through the installed ``cgen-tool`` command,

- ``generate`` on pybullet_data's mug (seed 0, 20 samples), and
- ``batch`` of three validation objects (``objects --export``; 4 samples each, 2 workers),

and keeps every number of each ``grasps.json`` and a digest of each USD stage (with the
work folder's absolute path taken out, so the check passes in another clone). ``check``
exits 1 and names the first difference when anything differs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pybullet_data

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "reference" / "behaviour.json"
CLI = Path(sys.executable).with_name("cgen-tool")


def run(*args: str) -> None:
    print("$ cgen-tool", " ".join(args), flush=True)
    subprocess.run([str(CLI), *args], check=True, stdout=subprocess.DEVNULL)


def folder_record(folder: Path, work: Path) -> dict:
    """The numbers of a results folder's grasps.json and its stage's digest."""
    def clean(text: str) -> str:
        return text.replace(str(work.resolve()), "<work>").replace(str(work), "<work>")

    grasps = json.loads(clean((folder / "grasps.json").read_text()))
    stage = next(folder.glob("stage.usd*"))
    return {"grasps": grasps, "stage": hashlib.sha256(clean(stage.read_text()).encode()).hexdigest(),
            "files": sorted(p.name for p in folder.iterdir())}


def record(work: Path) -> dict:
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    mug = Path(pybullet_data.getDataPath()) / "objects" / "mug.obj"
    shutil.copy(mug, work / "mug.obj")
    run("generate", str(work / "mug.obj"), "-n", "20", "--seed", "0", "--out", str(work / "generate"))
    run("objects", "--export", str(work / "inputs"), "--split", "val", "-n", "3")
    run("batch", str(work / "inputs"), "--out", str(work / "batch"), "-n", "4", "--workers", "2", "--no-previews")
    results = {"generate/mug": folder_record(work / "generate" / "mug", work)}
    for folder in sorted(p for p in (work / "batch").iterdir() if p.is_dir()):
        results[f"batch/{folder.name}"] = folder_record(folder, work)
    return results


def first_difference(a, b, where: str = "") -> str | None:
    if type(a) is not type(b):
        return f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{where}/{key}: only in the {'reference' if key in a else 'new run'}"
            found = first_difference(a[key], b[key], f"{where}/{key}")
            if found:
                return found
        return None
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} items vs {len(b)}"
        for k, (x, y) in enumerate(zip(a, b)):
            found = first_difference(x, y, f"{where}[{k}]")
            if found:
                return found
        return None
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["record", "check"])
    parser.add_argument("--work", type=Path, default=Path("out/behaviour"), help="Scratch folder.")
    args = parser.parse_args()
    results = record(args.work)
    if args.mode == "record":
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(results)} results folders in {REFERENCE}")
        return
    reference = json.loads(REFERENCE.read_text())
    difference = first_difference(reference, json.loads(json.dumps(results)))
    if difference:
        print(f"DIFFERENT: {difference}")
        sys.exit(1)
    grasps = sum(len(r["grasps"]["grasps"]) for r in results.values())
    print(f"same: {len(results)} results folders, {grasps} grasps, every number and stage digest equal")


if __name__ == "__main__":
    main()
