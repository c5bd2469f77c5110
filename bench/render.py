"""Time the headless preview renderer on a typical hand + object frame.

The target (docs/architecture.md, section 8) is 200 ms per 640x480 frame on a 2-core CPU
for the hand (~3k triangles) and a 10k-triangle object, scene construction included,
since a batch run renders each grasp once. The reference measured in the same run is
Open3D casting the frame's rays at the same meshes and nothing else: the ratio to it is
what shading, colour and the scene build add to the ray cast itself.

    .venv/bin/python bench/render.py [--frames 20]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import open3d as o3d
import torch
import trimesh

from cgen_tool.render import scene as R
from cgen_tool.hand.model import HandModel

TARGET_MS = 200.0


def hand_and_object() -> list[R.RenderMesh]:
    """The built-in hand with curled fingers, and a 10 000-triangle torus in its grip."""
    hand = HandModel.builtin("right")
    angles = torch.zeros(1, 15, 3)
    angles[..., 0] = 0.7
    pose = hand.project_to_limits(hand.pose_from_angles(torch.zeros(1, 3), angles))
    vertices = hand.skin(pose).vertices[0].detach().numpy()
    torus = trimesh.creation.torus(0.035, 0.012, major_sections=100, minor_sections=50)
    contact = R.heat_colors(np.linspace(0.0, 1.0, len(torus.vertices)))
    return [
        R.RenderMesh(vertices, hand.faces.numpy(), R.part_colors(hand.part_labels.numpy())),
        R.RenderMesh(torus.vertices + vertices.mean(0) + [0.02, -0.03, 0.0], torus.faces, contact),
    ]


def median_ms(fn, frames: int) -> float:
    fn()  # warm-up: first call loads Embree and allocates
    times = []
    for _ in range(frames):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    meshes = hand_and_object()
    camera = R.framing_camera(meshes, azimuth_deg=30, elevation_deg=40)
    scene = R.Scene(meshes)
    triangles = sum(len(m.faces) for m in meshes)
    print(f"{triangles} triangles, 640x480, {os.cpu_count()} CPUs, median of {args.frames} frames")
    raycaster = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        raycaster.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                                o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    rays = o3d.core.Tensor(camera.rays(640, 480))
    reference = median_ms(lambda: raycaster.cast_rays(rays), args.frames)
    print(f"{'reference: bare ray cast':30s} {reference:7.1f} ms/frame")
    for name, fn in [
        ("render() incl. scene build", lambda: R.render(meshes, camera, 640, 480)),
        ("Scene.render() reused scene", lambda: scene.render(camera, 640, 480)),
    ]:
        ms = median_ms(fn, args.frames)
        print(f"{name:30s} {ms:7.1f} ms/frame   {ms / reference:5.2f} x the bare ray cast   "
              f"target {TARGET_MS:.0f} ms: ratio {ms / TARGET_MS:.2f}")


if __name__ == "__main__":
    main()
