#!/usr/bin/env bash
# Import exported USD stages with Blender's own importer (bpy 4.2 from PyPI, headless) and
# check the rig (21 bones along the fingers), that each per-sample stage shows its own sample
# with the skinned hand within 1 mm of where the tool put it at the last frame (right and
# left hands: Blender drops mirrored joints' animation), and the contact colour.
#
#   scripts/blender_check.sh                        # the 'blender' export preset, cgen names
#   PRESET=maya NAMING=unreal scripts/blender_check.sh
#
# bpy is large (about 1 GB installed) and needs Python 3.11, so it lives in its own
# .venv-blender rather than in the project's venv. Exit codes: 0 match, 1 mismatch,
# 2 bpy (or Python 3.11) unavailable here.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PROJECT_PY="${PROJECT_PY:-$ROOT/.venv/bin/python}"
BLENDER_VENV="${BLENDER_VENV:-$ROOT/.venv-blender}"
PYTHON311="${PYTHON311:-python3.11}"
PRESET="${PRESET:-blender}"
NAMING="${NAMING:-cgen}"   # a joint naming preset (presets/export/naming/)

if ! "$BLENDER_VENV/bin/python" -c "import bpy" >/dev/null 2>&1; then
    if ! command -v "$PYTHON311" >/dev/null 2>&1; then
        echo "blender-check: $PYTHON311 not found; bpy 4.2 wheels exist for Python 3.11 only" >&2
        exit 2
    fi
    "$PYTHON311" -m venv "$BLENDER_VENV"
    if ! "$BLENDER_VENV/bin/python" -m pip install --quiet "bpy==4.2.*"; then
        echo "blender-check: could not install bpy==4.2.* (see pip's message above; it needs PyPI access and ~1 GB)" >&2
        exit 2
    fi
fi

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

# A stage of four samples (right, left, right, and a two-hand pair) with its per-sample stages,
# and the reference: each sample's hands as hand.skin poses them at the grasp, and the object's contact.
"$PROJECT_PY" - "$WORK" "$PRESET" "$NAMING" <<'EOF'
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from exporters.gltf import export_animated_glb, split_seams
from exporters.usd import export_stage

folder, preset, naming = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
hands = {side: HandModel.builtin(side) for side in ("right", "left")}
generator = torch.Generator().manual_seed(0)
grasps = []
for side in ("right", "left", "right"):
    hand = hands[side]
    raw = torch.randn(1, 48, generator=generator) * 0.4
    raw[0, :3] = torch.tensor([0.4, -1.1, 0.7]) + 0.3 * torch.randn(3, generator=generator)
    pose = hand.project_to_limits(raw)[0].detach().double().numpy()
    grasps.append(Grasp(side, pose, hand.asset.shape_space.default.copy(), np.array([0.09, 0.02, -0.01])))
# a two-hand pair as the fourth sample: a right hand and a left one on the other side, one sample
pair = []
for side, x in (("right", 0.09), ("left", -0.09)):
    raw = torch.randn(1, 48, generator=generator) * 0.4
    raw[0, :3] = torch.tensor([0.4, -1.1, 0.7]) * (1 if side == "right" else -1)
    pose = hands[side].project_to_limits(raw)[0].detach().double().numpy()
    pair.append(Grasp(side, pose, hands[side].asset.shape_space.default.copy(), np.array([x, 0.02, -0.01]), sample=3))
ball = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
points = np.asarray(ball.vertices)
contact = np.clip((points[:, 0] / 0.04 - 0.2) / 0.6, 0.0, 1.0)
grasps[0].maps = ContactMaps(points, points / 0.04, contact, np.zeros(len(points), int), points / 0.04)
export_stage(folder / "stage.usda", ObjectMesh("ball", ball.vertices, ball.faces), grasps + pair, hands, preset,
             naming=naming, sample_stages=True)
for k, grasp in enumerate(grasps):   # and each sample as an animated GLB, for Blender's glTF importer
    export_animated_glb(folder / f"sample_{k:03d}.glb", ObjectMesh("ball", ball.vertices, ball.faces), grasp,
                        hands[grasp.side], preset, naming=naming, contact=grasps)
reference = {f"vertices_{k:03d}": hands[g.side].skin_grasp(g).vertices[0].double().numpy() for k, g in enumerate(grasps)}
reference.update({f"vertices_003_{g.side}": hands[g.side].skin_grasp(g).vertices[0].double().numpy() for g in pair})
corners, _ = split_seams(hands["right"].asset.faces, hands["right"].asset.face_uv)
np.savez(folder / "reference.npz", contact=contact, glb_source=corners[:, 0], **reference)
EOF

"$BLENDER_VENV/bin/python" "$ROOT/tests/blender_import_check.py" "$WORK"
