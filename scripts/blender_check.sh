#!/usr/bin/env bash
# Import an exported USD stage with Blender's own importer (bpy 4.2 from PyPI, headless) and
# check that the skinned hand lands where the tool put it, within 1 mm at the last frame.
#
#   scripts/blender_check.sh            # the 'blender' export preset
#   PRESET=maya SIDE=left scripts/blender_check.sh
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
SIDE="${SIDE:-right}"     # left exercises the mirrored hand (Blender drops mirrored joints' animation)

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

# A sample stage and the reference: the hand as hand.skin poses it at the grasp.
"$PROJECT_PY" - "$WORK" "$PRESET" "$SIDE" <<'EOF'
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

from cgen_tool.core.types import Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from exporters.usd import export_stage

folder, preset, side = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
hand = HandModel.builtin(side)
raw = torch.randn(1, 48, generator=torch.Generator().manual_seed(0)) * 0.4
raw[0, :3] = torch.tensor([0.4, -1.1, 0.7])
pose = hand.project_to_limits(raw)[0].detach().double().numpy()
grasp = Grasp(side, pose, hand.asset.shape_space.default.copy(), np.array([0.09, 0.02, -0.01]))
ball = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
export_stage(folder / "stage.usda", ObjectMesh("ball", ball.vertices, ball.faces), [grasp], {side: hand}, preset)
t = lambda a: torch.as_tensor(a, dtype=hand.dtype)[None]
posed = hand.skin(t(grasp.pose), t(grasp.shape), t(grasp.trans)).vertices[0].double().numpy()
np.save(folder / "reference.npy", posed)
EOF

"$BLENDER_VENV/bin/python" "$ROOT/tests/blender_import_check.py" "$WORK/stage.usda" "$WORK/reference.npy"
