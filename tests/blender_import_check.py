"""Does Blender's own USD importer see the stages we exported? Run with a Python that has bpy 4.2.

    python blender_import_check.py FOLDER [--tolerance-mm 1.0]

``FOLDER`` holds ``stage.usda``, its per-sample stages ``samples/sample_NNN.usda`` and
``reference.npz``: for each sample ``vertices_NNN`` ``[V, 3]``, the skinned hand at the
stage's last frame in the tool's internal frame (metres, Y-up) as ``hand.skin`` computes it
(for a two-hand sample ``vertices_NNN_right`` and ``vertices_NNN_left``, both hands), and
``contact`` (the object's per-vertex contact). Each per-sample stage (and the main stage,
which shows sample 0) is imported with ``bpy.ops.wm.usd_import`` into an empty scene and
checked:

- one armature with 21 bones (16 joints and 5 fingertips); every bone with a child points at
  it (head-to-tail within 10 degrees of the head-to-child-head direction; the wrist at its
  middle-finger child), and a fingertip bone carries no vertex weight;
- the mesh it deforms, evaluated through the depsgraph at the last frame, matches that
  sample's reference within the tolerance (Blender is Z-up: the importer turns a Y-up stage
  by +90 degrees about X, the turn the exporter bakes into a Z-up stage; and Blender 4.2
  ignores metersPerUnit, so the reference is divided by it);
- the object's contact colour arrives as a colour attribute Blender shows (``displayColor``),
  red where the contact is high; the hand has a skin-toned material and skin vertex colours.

Each ``sample_NNN.glb`` in the folder goes through Blender's glTF importer the same way
(21 bones, an action, the hand at the action's last frame within the tolerance).

Prints one line per file and exits 0 when all match, 1 otherwise. Not a pytest module (no
``test_`` prefix): the project's test Python has no bpy.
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
BONES = 21
MAX_BONE_ANGLE_DEG = 10.0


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


def skinned_meshes() -> dict[str, tuple[bpy.types.Object, bpy.types.Object]]:
    """Each armature, by the side its name says ("right", "left"), with the one mesh its
    Armature modifier deforms."""
    out = {}
    for armature in (o for o in bpy.data.objects if o.type == "ARMATURE"):
        meshes = [o for o in bpy.data.objects if o.type == "MESH"
                  and any(m.type == "ARMATURE" and m.object == armature for m in o.modifiers)]
        if len(meshes) != 1:
            raise RuntimeError(f"expected one mesh skinned to {armature.name}, found {len(meshes)}")
        name = armature.name.lower()
        out["right" if "right" in name else "left" if "left" in name else armature.name] = (armature, meshes[0])
    return out


def skinned_mesh() -> tuple[bpy.types.Object, bpy.types.Object]:
    """The single armature and the mesh object its Armature modifier deforms."""
    found = skinned_meshes()
    if len(found) != 1:
        raise RuntimeError(f"expected one armature (one sample's hand), found {len(found)}")
    return next(iter(found.values()))


def bone_problems(armature: bpy.types.Object, mesh: bpy.types.Object) -> list[str]:
    """Bones that do not point at their child, and fingertip bones that deform the mesh."""
    problems = []
    for bone in armature.data.bones:
        children = list(bone.children)
        if not children:
            group = mesh.vertex_groups.get(bone.name)
            weighted = group is not None and any(
                g.group == group.index and g.weight > 0 for v in mesh.data.vertices for g in v.groups)
            if weighted:
                problems.append(f"fingertip bone {bone.name} deforms the mesh")
            continue
        child = children[0] if len(children) == 1 else next(
            (c for c in children if "middle" in c.name.lower()), None)
        if child is None:
            problems.append(f"bone {bone.name} has {len(children)} children and none is the middle finger")
            continue
        axis = np.array(bone.tail_local) - np.array(bone.head_local)
        target = np.array(child.head_local) - np.array(bone.head_local)
        cosine = axis @ target / (np.linalg.norm(axis) * np.linalg.norm(target))
        angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        if angle > MAX_BONE_ANGLE_DEG:
            problems.append(f"bone {bone.name} points {angle:.1f} deg away from {child.name}")
    return problems


def evaluated_vertices(obj: bpy.types.Object, frame: int) -> np.ndarray:
    """World-space vertices of ``obj`` after its modifiers (the skinning) at ``frame``."""
    bpy.context.scene.frame_set(frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    data = evaluated.to_mesh()
    try:
        local = np.empty(len(data.vertices) * 3)
        data.vertices.foreach_get("co", local)
        local = local.reshape(-1, 3)
        world = np.array(evaluated.matrix_world)
        return local @ world[:3, :3].T + world[:3, 3]
    finally:
        evaluated.to_mesh_clear()


def contact_colour_problem(contact: np.ndarray) -> str | None:
    """None when the object mesh has a displayColor colour attribute that is red where the
    contact is high and grey where it is none."""
    for obj in bpy.data.objects:
        if obj.type != "MESH" or obj.data.color_attributes.get("displayColor") is None:
            continue
        attribute = obj.data.color_attributes["displayColor"]
        if attribute.domain != "POINT" or len(attribute.data) != len(contact):
            continue
        colours = np.empty(len(attribute.data) * 4)
        attribute.data.foreach_get("color", colours)
        colours = colours.reshape(-1, 4)
        hot, cold = contact > 0.8, contact < 0.05
        if not hot.any() or not cold.any():
            return "the reference contact has no hot and no cold vertices"
        redness = colours[:, 0] - colours[:, 1]
        if redness[hot].mean() > 0.3 and abs(redness[cold]).mean() < 0.05:
            return None
        return f"{obj.name}'s displayColor is not red where the contact is high"
    return "no mesh with the object's per-vertex displayColor attribute"


def skin_problem(mesh: bpy.types.Object) -> str | None:
    """None when the hand has a material with a skin-toned base colour and skin vertex colours."""
    if not mesh.material_slots or mesh.material_slots[0].material is None:
        return f"{mesh.name} has no material"
    nodes = mesh.material_slots[0].material.node_tree.nodes
    principled = next((n for n in nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if principled is None:
        return f"{mesh.name}'s material has no Principled BSDF"
    base = np.array(principled.inputs["Base Color"].default_value[:3])
    if not (base[0] > base[1] > base[2] and base[0] > 0.5):
        return f"{mesh.name}'s base colour {base.round(2).tolist()} is not a skin tone"
    attribute = mesh.data.color_attributes.get("displayColor")
    if attribute is None or len(attribute.data) != len(mesh.data.vertices):
        return f"{mesh.name} has no per-vertex skin colour"
    colours = np.empty(len(attribute.data) * 4)
    attribute.data.foreach_get("color", colours)
    colours = colours.reshape(-1, 4)
    if not (colours[:, 0] > colours[:, 2]).all():
        return f"{mesh.name}'s vertex colours are not skin tones"
    return None


def check(stage: Path, expected_internal: dict[str, np.ndarray], contact: np.ndarray,
          tolerance_m: float) -> tuple[bool, str]:
    """``expected_internal``: the sample's hands by side (``{"hand": ...}`` for a one-hand
    sample, whichever its side; ``{"right": ..., "left": ...}`` for a pair)."""
    meters_per_unit = stage_meters_per_unit(stage)
    import_stage(stage)
    found = skinned_meshes()
    if set(expected_internal) == {"hand"}:
        if len(found) != 1:
            return False, f"expected one armature (one sample's hand), found {len(found)}"
        hands = {"hand": next(iter(found.values()))}
    elif set(found) != set(expected_internal):
        return False, f"expected the armatures of {sorted(expected_internal)}, found {sorted(found)}"
    else:
        hands = found
    colour = contact_colour_problem(contact)
    if colour:
        return False, colour
    frame = bpy.context.scene.frame_end
    worst, parts = 0.0, []
    for key, (armature, mesh) in sorted(hands.items()):
        bones = len(armature.data.bones)
        if bones != BONES:
            return False, f"armature {armature.name} has {bones} bones, expected {BONES}"
        problems = bone_problems(armature, mesh)
        if problems:
            return False, "; ".join(problems[:3])
        if armature.animation_data is None or armature.animation_data.action is None:
            return False, f"armature {armature.name} has no animation (was a joint transform mirrored?)"
        colour = skin_problem(mesh)
        if colour:
            return False, colour
        expected = expected_internal[key] @ Y_TO_Z.T / meters_per_unit
        vertices = evaluated_vertices(mesh, frame)
        if vertices.shape != expected.shape:
            return False, f"mesh {mesh.name} has {len(vertices)} vertices, reference {len(expected)}"
        error = np.abs(vertices - expected).max() * meters_per_unit
        worst = max(worst, error)
        parts.append(f"{armature.name}: {bones} bones along the fingers ({armature.data.bones[1].name}, ...), "
                     f"{len(vertices)} vertices, max error {error * 1e3:.3f} mm")
    summary = f"{'; '.join(parts)} at frame {frame}; contact colour shown, skin material"
    return worst <= tolerance_m, summary


def check_glb(path: Path, expected_internal: np.ndarray, source: np.ndarray, tolerance_m: float) -> tuple[bool, str]:
    """The same sample through Blender's glTF importer: 21 bones, an action, and the skinned
    mesh at the last frame where the tool puts it (glTF vertices split at UV seams map back
    to the tool's through ``source``; glTF is Y-up metres, Blender turns it to Z-up)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if "FINISHED" not in bpy.ops.import_scene.gltf(filepath=str(path)):
        return False, "import_scene.gltf failed"
    armature, mesh = skinned_mesh()
    if len(armature.data.bones) != BONES:
        return False, f"armature {armature.name} has {len(armature.data.bones)} bones, expected {BONES}"
    action = armature.animation_data.action if armature.animation_data else None
    if action is None:
        return False, f"armature {armature.name} has no action"
    frame = int(round(action.frame_range[1]))
    vertices = evaluated_vertices(mesh, frame)
    if len(vertices) != len(source):
        return False, f"mesh {mesh.name} has {len(vertices)} vertices, the file {len(source)}"
    error = np.abs(vertices - (expected_internal @ Y_TO_Z.T)[source]).max()
    return error <= tolerance_m, (f"{len(armature.data.bones)} bones, action '{action.name}', "
                                  f"max error {error * 1e3:.3f} mm at frame {frame}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--tolerance-mm", type=float, default=1.0)
    args = parser.parse_args(argv)
    reference = np.load(args.folder / "reference.npz")
    stages = [(args.folder / "stage.usda", 0)] + [
        (path, int(path.stem.split("_")[-1])) for path in sorted((args.folder / "samples").glob("sample_*.usda"))]
    failures = 0
    for stage, index in stages:
        key = f"vertices_{index:03d}"
        expected = ({"hand": reference[key]} if key in reference.files else
                    {side: reference[f"{key}_{side}"] for side in ("right", "left")})
        try:
            ok, summary = check(stage, expected, reference["contact"], args.tolerance_mm * 1e-3)
        except Exception as exc:  # an importer failure is a result of this check, not a crash
            ok, summary = False, f"{exc.__class__.__name__}: {exc}"
        failures += not ok
        name = stage.relative_to(args.folder)
        print(f"{PREFIX}: {'ok' if ok else 'MISMATCH'}: bpy {bpy.app.version_string}: {name}: {summary}")
    for glb in sorted(args.folder.glob("sample_*.glb")):
        index = int(glb.stem.split("_")[-1])
        try:
            ok, summary = check_glb(glb, reference[f"vertices_{index:03d}"], reference["glb_source"],
                                    args.tolerance_mm * 1e-3)
        except Exception as exc:
            ok, summary = False, f"{exc.__class__.__name__}: {exc}"
        failures += not ok
        print(f"blender-gltf-import: {'ok' if ok else 'MISMATCH'}: bpy {bpy.app.version_string}: {glb.name}: {summary}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
