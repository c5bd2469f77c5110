"""Does Blender's own USD importer see the hand we exported? Run with a Python that has bpy 4.2.

    python blender_import_check.py STAGE.usda REFERENCE.npy [--tolerance-mm 1.0]

``REFERENCE.npy`` holds the skinned hand's vertices ``[V, 3]`` at the stage's last frame in
the tool's internal frame (metres, Y-up), as ``hand.skin`` computes them. The script imports
the stage with ``bpy.ops.wm.usd_import``, finds the armature (16 bones) and the mesh it
deforms, evaluates that mesh at the last frame through the depsgraph and compares it with
the reference mapped into Blender's world: Blender is Z-up (the importer turns a Y-up stage
by +90 degrees about X, the same turn the exporter bakes into a Z-up stage, so both arrive
as ``Rx(+90) p``), and Blender 4.2's importer ignores metersPerUnit: one stage unit becomes
one Blender unit, so a centimetre stage arrives 100 times larger and the reference is
divided by metersPerUnit to match.

Prints one line and exits 0 on a match, 1 on a mismatch or a failed import. Not a pytest
module (no ``test_`` prefix): the project's test Python has no bpy.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import bpy
import numpy as np

Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PREFIX = "blender-usd-import"


def stage_meters_per_unit(stage: Path) -> float:
    """metersPerUnit from the .usda header (bpy's wheel does not promise the pxr module)."""
    match = re.search(r"^\s*metersPerUnit\s*=\s*([0-9.eE+-]+)", stage.read_text(errors="replace")[:4000], re.M)
    return float(match.group(1)) if match else 0.01   # USD's fallback when unauthored


def import_stage(stage: Path) -> None:
    """Import into an empty scene, taking the frame range from the stage."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=str(stage), import_skeletons=True, set_frame_range=True)
    if "FINISHED" not in result:
        raise RuntimeError(f"usd_import returned {sorted(result)}")


def skinned_mesh() -> tuple[bpy.types.Object, bpy.types.Object]:
    """The single armature and the mesh object its Armature modifier deforms."""
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if len(armatures) != 1:
        raise RuntimeError(f"expected one armature, found {len(armatures)}")
    armature = armatures[0]
    meshes = [o for o in bpy.data.objects if o.type == "MESH"
              and any(m.type == "ARMATURE" and m.object == armature for m in o.modifiers)]
    if len(meshes) != 1:
        raise RuntimeError(f"expected one mesh skinned to {armature.name}, found {len(meshes)}")
    return armature, meshes[0]


def evaluated_vertices(obj: bpy.types.Object, frame: int) -> np.ndarray:
    """World-space vertices of ``obj`` after its modifiers (the skinning) at ``frame``."""
    bpy.context.scene.frame_set(frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        local = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", local)
        local = local.reshape(-1, 3)
        world = np.array(evaluated.matrix_world)
        return local @ world[:3, :3].T + world[:3, 3]
    finally:
        evaluated.to_mesh_clear()


def check(stage: Path, reference: Path, tolerance_m: float) -> tuple[bool, str]:
    meters_per_unit = stage_meters_per_unit(stage)
    expected = np.load(reference) @ Y_TO_Z.T / meters_per_unit
    import_stage(stage)
    armature, mesh = skinned_mesh()
    bones = len(armature.data.bones)
    if bones != 16:
        return False, f"armature {armature.name} has {bones} bones, expected 16"
    if armature.animation_data is None or armature.animation_data.action is None:
        return False, f"armature {armature.name} has no animation (was a joint transform mirrored?)"
    frame = bpy.context.scene.frame_end
    vertices = evaluated_vertices(mesh, frame)
    if vertices.shape != expected.shape:
        return False, f"mesh {mesh.name} has {len(vertices)} vertices, reference {len(expected)}"
    error = np.abs(vertices - expected).max() * meters_per_unit
    summary = f"{bones} bones, {len(vertices)} vertices, max error {error * 1e3:.3f} mm at frame {frame}"
    return error <= tolerance_m, summary


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", type=Path)
    parser.add_argument("reference", type=Path)
    parser.add_argument("--tolerance-mm", type=float, default=1.0)
    args = parser.parse_args(argv)
    try:
        ok, summary = check(args.stage, args.reference, args.tolerance_mm * 1e-3)
    except Exception as exc:  # an importer failure is a result of this check, not a crash
        ok, summary = False, f"{exc.__class__.__name__}: {exc}"
    print(f"{PREFIX}: {'ok' if ok else 'MISMATCH'}: bpy {bpy.app.version_string}: {summary}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
