"""The app's 3D view: an orbit camera and the app's scene, ray cast as previews are.

The window shows these images in an ``ImageWidget`` instead of drawing its scene through
Filament. On a machine without a GPU Filament runs on Mesa's CPU Vulkan driver, which drops
triangles and hung at random; the ray caster (:mod:`cgen_tool.render.scene`) draws the same
picture every time, 640 x 480 in about 50 ms on 2 cores, so what the viewport shows is what
the previews, the README's pictures and the tests see. Picking casts one ray through the
same camera, so a picked point is exactly the surface point under the cursor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cgen_tool.render import scene as render

if TYPE_CHECKING:
    from cgen_tool.app.desktop.model import AppModel

OBJECT_GREY = (0.62, 0.66, 0.72)
REGION_TINT = (0.25, 0.55, 0.95)
WIRE_COLOR = np.array([40, 40, 48], np.uint8)
WIRE_WIDTH = 0.03          # barycentric distance to an edge drawn as wire
BACKGROUND = (0.93, 0.94, 0.95)
ORBIT_DEG_PER_PX = 0.4
ZOOM_STEP = 1.15


@dataclass
class OrbitCamera:
    """A camera orbiting ``target``: azimuth about +Y, elevation towards +Y, ``distance`` in metres."""

    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    distance: float = 0.4
    azimuth_deg: float = 35.0
    elevation_deg: float = 25.0
    fov_deg: float = 35.0

    def camera(self) -> render.Camera:
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        offset = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        return render.Camera(eye=self.target + self.distance * offset, target=self.target, fov_deg=self.fov_deg)

    def frame(self, centre: np.ndarray, radius: float, aspect: float = 4 / 3) -> None:
        """Aim at a sphere and back off until it fills the view."""
        self.target = np.asarray(centre, float)
        fov = math.radians(self.fov_deg) * min(1.0, aspect)
        self.distance = 1.15 * radius / math.sin(fov / 2)

    def orbit(self, dx_px: float, dy_px: float) -> None:
        self.azimuth_deg = (self.azimuth_deg - ORBIT_DEG_PER_PX * dx_px) % 360.0
        self.elevation_deg = float(np.clip(self.elevation_deg + ORBIT_DEG_PER_PX * dy_px, -89.0, 89.0))

    def pan(self, dx_px: float, dy_px: float, height_px: int) -> None:
        """Move the target with the cursor: one pixel is one pixel's width at the target."""
        _, right, up = self.camera().basis()
        metres_per_px = 2 * self.distance * math.tan(math.radians(self.fov_deg) / 2) / max(1, height_px)
        self.target = self.target + metres_per_px * (-dx_px * right + dy_px * up)

    def zoom(self, steps: float) -> None:
        """Closer for positive steps (the wheel towards the screen), farther for negative."""
        self.distance = float(np.clip(self.distance * ZOOM_STEP ** -steps, 1e-3, 100.0))

    def ray(self, x_px: float, y_px: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """``(origin, unit direction)`` through the pixel at ``(x, y)`` of a ``width x height`` view."""
        cam = self.camera()
        forward, right, up = cam.basis()
        focal = 0.5 * height / math.tan(math.radians(cam.fov_deg) / 2)
        direction = forward + (x_px - width / 2) / focal * right + (height / 2 - y_px) / focal * up
        return np.asarray(cam.eye, float), direction / np.linalg.norm(direction)


def object_colours(model: AppModel) -> np.ndarray:
    """``[V, 3]`` the object's colours: grey, or the selected sample's contact heat map, with
    the picked region tinted."""
    from exporters.looks import object_colors, object_contact

    obj = model.object
    colours = np.tile(np.asarray(OBJECT_GREY), (len(obj.vertices), 1))
    sample = model.samples[model.selected] if model.selected is not None else None
    if model.view.heat_map and sample is not None:
        if sample.partner is not None:      # a two-hand pair: where each hand touches, in its colour
            colours = object_colors(obj, list(sample.grasps))
            colours = colours if colours is not None else np.tile(np.asarray(OBJECT_GREY), (len(obj.vertices), 1))
        else:
            contact = object_contact(obj, [sample.grasp])
            if contact is not None:
                colours = render.heat_colors(contact)
    if model.region:
        radius = model.settings.region_radius_cm / 100.0
        near = np.zeros(len(obj.vertices), bool)
        for point in model.region:
            near |= np.linalg.norm(obj.vertices - np.asarray(point), axis=1) < radius
        colours[near] = 0.45 * colours[near] + 0.55 * np.asarray(REGION_TINT)
    return colours


def hand_meshes(model: AppModel, frame_vertices: list[np.ndarray] | None) -> list[render.RenderMesh]:
    """The selected sample's hands (at the timeline's frame when given, one ``[V, 3]`` a hand),
    skin or part colours; a two-hand pair's hands each in its hand's colour."""
    if model.selected is None:
        return []
    sample = model.samples[model.selected]
    meshes = []
    for k, grasp in enumerate(sample.grasps):
        hand = model.hand(grasp.side)
        vertices = frame_vertices[k] if frame_vertices is not None else hand.skin_grasp(grasp).vertices[0].numpy()
        colours = render.part_colors(hand.part_labels.numpy()) if model.view.part_colours else None
        base = render.SKIN_COLOR if sample.partner is None else render.HAND_COLORS[grasp.side]
        meshes.append(render.RenderMesh(vertices, hand.faces.numpy(), colors=colours, base_color=base))
    return meshes


def sequence_meshes(model: AppModel) -> list[render.RenderMesh]:
    """The hands of the loaded two-hand sequence at the current frame; with the contact heat
    map on, where each touches the other in its contact colour (as ``sequence --sheet`` draws)."""
    from cgen_tool.core.sequence import trimmed
    from cgen_tool.measure.touch import posed_tracks
    from cgen_tool.render.sequence_preview import frame_meshes

    if not any(track.present[model.frame] for track in model.sequence.tracks.values()):
        return []
    here = trimmed(model.sequence, model.frame, model.frame + 1)
    posed = posed_tracks(here, model.hand)
    if model.view.heat_map:
        return frame_meshes(here, model.hand, posed, 0)
    return [render.RenderMesh(posed[side][0], model.hand(side).faces.numpy(), base_color=render.HAND_COLORS[side])
            for side in here.tracks]


def approach_frames(model: AppModel) -> list[np.ndarray] | None:
    """``[K, V, 3]`` for each hand of the selected sample: its approach animation in the stage
    (the export preset's)."""
    from exporters.animation import hand_sample, resolve_settings, sample_vertices

    if model.selected is None:
        return None
    settings = resolve_settings(model.settings.export_preset)
    frames = []
    for grasp in model.samples[model.selected].grasps:
        hand = model.hand(grasp.side)
        frames.append(sample_vertices(hand_sample(grasp, hand, np.zeros(48), settings), hand))
    return frames


def render_view(model: AppModel, camera: OrbitCamera, width: int, height: int,
                frames: list[np.ndarray] | None = None) -> np.ndarray:
    """``[H, W, 3]`` uint8: the app's scene. ``frames``: :func:`approach_frames`, shown at the
    view's time. Object opacity below 1 blends in the view without the object."""
    meshes: list[render.RenderMesh] = []
    if model.object is not None:
        meshes.append(render.RenderMesh(model.object.vertices, model.object.faces, colors=object_colours(model)))
    if model.sequence is not None and model.view.sequence:
        meshes += sequence_meshes(model)
    else:
        vertices = None
        if frames is not None and model.view.time < 1.0:
            vertices = [hand[int(round(model.view.time * (len(hand) - 1)))] for hand in frames]
        meshes += hand_meshes(model, vertices)
    background = np.asarray(BACKGROUND)
    if not meshes:
        return np.full((height, width, 3), render.to_uint8(background), np.uint8)
    cam = camera.camera()
    image, mesh_id, edge = render.Scene(meshes).render_layers(cam, width, height, tuple(background))
    has_object = model.object is not None
    if has_object and model.view.object_opacity < 1.0 and len(meshes) > 1:
        behind = render.Scene(meshes[1:]).render(cam, width, height, tuple(background))
        alpha = float(np.clip(model.view.object_opacity, 0.0, 1.0))
        front = mesh_id == 0
        image[front] = (alpha * image[front] + (1 - alpha) * behind[front]).astype(np.uint8)
    if model.view.wireframe:
        image[edge < WIRE_WIDTH] = WIRE_COLOR
    return image


class Picker:
    """Surface points under the cursor: one ray each through the view's camera, cast into the
    object's ray-casting scene, built once per object (a paint stroke picks many times)."""

    def __init__(self) -> None:
        self._object: object = None
        self._scene = None

    def __call__(self, model: AppModel, camera: OrbitCamera, x_px: float, y_px: float, width: int,
                 height: int) -> np.ndarray | None:
        """The object's surface point under the pixel ``(x, y)``, or None where the ray misses it."""
        import open3d as o3d

        if model.object is None:
            return None
        if self._object is not model.object:
            self._object, self._scene = model.object, o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(model.object.vertices.astype(np.float32)),
                                      o3d.core.Tensor(model.object.faces.astype(np.uint32)))
        origin, direction = camera.ray(x_px, y_px, width, height)
        ray = np.concatenate([origin, direction]).astype(np.float32)[None]
        t_hit = float(self._scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
        return origin + t_hit * direction if math.isfinite(t_hit) else None
