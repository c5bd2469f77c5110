"""Headless preview renderer: Embree ray casting through Open3D's ``RaycastingScene``.

Batch runs render thumbnails, contact-map sheets and turntables on 2-core machines with
no display and no GPU. Filament's ``OffscreenRenderer`` needs a (software) Vulkan there
and takes seconds to minutes per frame, so previews are ray cast instead: one primary
ray per pixel, then smooth shading in numpy from per-vertex normals and colours
interpolated with the hit's barycentric coordinates.

Conventions: colours are sRGB in ``0..1`` (shading happens in linear light and is
encoded back to sRGB); images are ``[H, W, 3]`` uint8; the world is y-up for orbit
cameras (azimuth turns about +y, elevation lifts towards +y).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from PIL import Image, ImageDraw, ImageFont

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.geometry import unit, vertex_normals

RGB = tuple[float, float, float]
SKIN_COLOR: RGB = (0.86, 0.66, 0.55)   # every preview's hands, in sRGB
# Where two hands are drawn together, the left one a shade darker, so each reads as one hand.
HAND_COLORS: dict[str, RGB] = {"right": SKIN_COLOR, "left": (0.72, 0.55, 0.48)}

# Lighting, in linear light. The headlight keeps every visible surface lit whatever the
# view; the key light from the camera's upper left gives the form; the specular term is
# kept weak because previews are about shape and contact, not materials.
AMBIENT = 0.08
HEADLIGHT = 0.40
KEY_LIGHT = 0.50
SPECULAR = 0.18
SHININESS = 40.0
# Key light direction in camera coordinates (towards viewer, up, right).
_KEY_IN_CAMERA = np.array([0.6, 0.6, -0.5]) / np.linalg.norm([0.6, 0.6, -0.5])

DEFAULT_COLOR: RGB = (0.78, 0.78, 0.78)


@dataclass
class RenderMesh:
    """A triangle mesh to render.

    ``vertices [V, 3]`` float, ``faces [F, 3]`` int, ``colors [V, 3]`` sRGB in 0..1 or
    None, in which case every vertex gets ``base_color``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    base_color: RGB = DEFAULT_COLOR

    def __post_init__(self) -> None:
        # Embree reads indices unchecked; a bad index must fail here, not crash the process.
        v, f = np.shape(self.vertices), np.shape(self.faces)
        if len(v) != 2 or v[1] != 3 or len(f) != 2 or f[1] != 3:
            raise ValueError(f"expected vertices [V, 3] and faces [F, 3], got {v} and {f}")
        if f[0] and (np.min(self.faces) < 0 or np.max(self.faces) >= v[0]):
            raise ValueError(f"faces index vertices outside 0..{v[0] - 1}")

    def vertex_colors(self) -> np.ndarray:
        """``[V, 3]`` float32 sRGB colours, clipped to 0..1."""
        n = len(self.vertices)
        if self.colors is None:
            return np.broadcast_to(np.asarray(self.base_color, np.float32), (n, 3)).copy()
        colors = np.asarray(self.colors, np.float32)
        if colors.shape != (n, 3):
            raise ValueError(f"colors must be [V, 3] = [{n}, 3], got {colors.shape}")
        return np.clip(colors, 0.0, 1.0)


@dataclass
class Camera:
    """A pinhole camera looking from ``eye`` at ``target``; ``fov_deg`` is the vertical field of view."""

    eye: Sequence[float]
    target: Sequence[float]
    up: Sequence[float] = (0.0, 1.0, 0.0)
    fov_deg: float = 35.0

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orthonormal ``(forward, right, up)`` of the image plane, each ``[3]``."""
        forward = unit(np.subtract(self.target, self.eye, dtype=np.float64))
        right = np.cross(forward, np.asarray(self.up, np.float64))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("camera up vector is parallel to the viewing direction")
        right = unit(right)
        return forward, right, np.cross(right, forward)

    def rays(self, width: int, height: int) -> np.ndarray:
        """``[H, W, 6]`` float32 rays through the pixel centres: origin then unit direction."""
        forward, right, up = (np.asarray(a, np.float32) for a in self.basis())
        focal = np.float32(0.5 * height / math.tan(math.radians(self.fov_deg) / 2))
        x = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) / focal     # [W]
        y = (height / 2 - np.arange(height, dtype=np.float32) - 0.5) / focal   # [H]
        dirs = (forward + x[:, None] * right)[None] + (y[:, None] * up)[:, None]   # [H, W, 3]
        # the basis is orthonormal, so |dir|^2 = 1 + x^2 + y^2 without a per-pixel norm
        inv_norm = 1.0 / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)       # [H, W]
        rays = np.empty((height, width, 6), np.float32)
        rays[..., :3] = np.asarray(self.eye, np.float32)
        rays[..., 3:] = dirs * inv_norm[..., None]
        return rays


class Scene:
    """Meshes packed into one ray-casting scene; build once, render from many cameras.

    All meshes are concatenated into a single triangle list so one ``cast_rays`` call
    and one gather per attribute shade the whole image, whatever the number of meshes.
    """

    def __init__(self, meshes: Sequence[RenderMesh]):
        if not meshes:
            raise ValueError("nothing to render: no meshes")
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        self.vertices = np.concatenate([np.asarray(m.vertices, np.float32) for m in meshes])      # [V, 3]
        self.faces = np.concatenate(                                                              # [F, 3]
            [np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, offsets)]
        ).astype(np.uint32)
        self.normals = vertex_normals(self.vertices, self.faces)                                  # [V, 3] unit
        self.albedo = srgb_to_linear(np.concatenate([m.vertex_colors() for m in meshes]))         # [V, 3] linear
        self.mesh_of_face = np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes])   # [F]
        self._vertex_ranges = [(o, o + len(m.vertices)) for m, o in zip(meshes, offsets)]
        self._raycaster = o3d.t.geometry.RaycastingScene()
        self._raycaster.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    def render(self, camera: Camera, width: int = 640, height: int = 480, background: RGB = (1.0, 1.0, 1.0)) -> np.ndarray:
        """``[H, W, 3]`` uint8 image of the scene seen by ``camera``."""
        return self.render_layers(camera, width, height, background)[0]

    def render_layers(self, camera: Camera, width: int = 640, height: int = 480,
                      background: RGB = (1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The image, and per pixel the number of the mesh it shows (-1: background) and its
        distance to the nearest edge of its triangle in barycentric units (inf: background),
        for views that blend a mesh or draw wireframes: ``([H, W, 3] uint8, [H, W], [H, W])``."""
        rays = camera.rays(width, height)
        hits = {k: v.numpy() for k, v in self._raycaster.cast_rays(o3d.core.Tensor(rays)).items()}
        hit = np.isfinite(hits["t_hit"])                                   # [H, W]
        image = np.empty((height, width, 3), np.uint8)
        image[:] = to_uint8(np.asarray(background, np.float32))
        mesh_id = np.full((height, width), -1, np.int64)
        edge = np.full((height, width), np.inf, np.float32)
        if hit.any():
            uvs = hits["primitive_uvs"][hit]
            color = self._shade(
                camera,
                view_dirs=rays[..., 3:][hit],
                triangles=self.faces[hits["primitive_ids"][hit]],
                uvs=uvs,
                face_normals=hits["primitive_normals"][hit],
            )
            image[hit] = to_uint8(linear_to_srgb(color))
            mesh_id[hit] = self.mesh_of_face[hits["primitive_ids"][hit]]
            edge[hit] = np.minimum(np.minimum(uvs[:, 0], uvs[:, 1]), 1.0 - uvs[:, 0] - uvs[:, 1])
        return image, mesh_id, edge

    def _shade(
        self,
        camera: Camera,
        view_dirs: np.ndarray,     # [N, 3] unit ray directions of the hit pixels
        triangles: np.ndarray,     # [N, 3] vertex indices of the hit triangles
        uvs: np.ndarray,           # [N, 2] barycentric (u, v): p = (1-u-v) a + u b + v c
        face_normals: np.ndarray,  # [N, 3] geometric normals of the hit triangles
    ) -> np.ndarray:
        """``[N, 3]`` linear-light colour of each hit: ambient + Lambert (headlight, key) + Blinn-Phong."""
        weights = np.stack([1.0 - uvs[:, 0] - uvs[:, 1], uvs[:, 0], uvs[:, 1]], axis=1)   # [N, 3]
        normal = unit(np.einsum("nk,nkc->nc", weights, self.normals[triangles]))
        albedo = np.einsum("nk,nkc->nc", weights, self.albedo[triangles])
        # Two-sided lighting: turn normals of back faces towards the viewer, so open or
        # inconsistently wound meshes still shade (the hand and most assets are closed).
        back = np.einsum("nc,nc->n", face_normals, view_dirs) > 0
        normal[back] *= -1.0
        to_viewer = -view_dirs
        forward, right, up = camera.basis()
        key = (_KEY_IN_CAMERA[0] * -forward + _KEY_IN_CAMERA[1] * up + _KEY_IN_CAMERA[2] * right).astype(np.float32)
        lambert_head = np.clip(normal @ -forward.astype(np.float32), 0.0, None)
        lambert_key = np.clip(normal @ key, 0.0, None)
        half = unit(to_viewer + key)
        specular = np.clip(np.einsum("nc,nc->n", normal, half), 0.0, None) ** SHININESS * (lambert_key > 0)
        diffuse = AMBIENT + HEADLIGHT * lambert_head + KEY_LIGHT * lambert_key
        return albedo * diffuse[:, None] + (SPECULAR * specular)[:, None]

    def visible_share(self, camera: Camera, mesh: int) -> float:
        """Share of mesh number ``mesh``'s vertices that ``camera`` sees unhidden by the other meshes.

        A hand seen only through the object it holds shows nothing of the grasp; this is
        how previews pick the views that show it. A vertex hidden by its own mesh (the
        back of the hand) still counts as seen: that mesh is what the pixel shows.
        """
        start, stop = self._vertex_ranges[mesh]
        eye = np.asarray(camera.eye, np.float32)
        to_points = self.vertices[start:stop] - eye                              # [N, 3]
        distance = np.linalg.norm(to_points, axis=1)
        rays = np.concatenate([np.broadcast_to(eye, to_points.shape), to_points / distance[:, None]], axis=1)
        hits = self._raycaster.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t_hit, face = hits["t_hit"].numpy(), hits["primitive_ids"].numpy()
        first = np.isfinite(t_hit)
        hidden = first & (t_hit < distance - 1e-6 * distance.max())
        hidden[first] &= self.mesh_of_face[face[first]] != mesh
        return float(1.0 - hidden.mean()) if len(hidden) else 0.0

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """``(centre [3], radius)``: centre of the bounding box, radius to the farthest vertex."""
        centre = 0.5 * (self.vertices.min(0) + self.vertices.max(0))
        return centre.astype(np.float64), float(np.linalg.norm(self.vertices - centre, axis=1).max())


def render(
    meshes: Sequence[RenderMesh],
    camera: Camera,
    width: int = 640,
    height: int = 480,
    background: RGB = (1.0, 1.0, 1.0),
) -> np.ndarray:
    """Render ``meshes`` once: ``[H, W, 3]`` uint8. Use :class:`Scene` to render many views."""
    return Scene(meshes).render(camera, width, height, background)


# -- cameras --------------------------------------------------------------------------

def orbit_camera(
    centre: Sequence[float],
    radius: float,
    azimuth_deg: float,
    elevation_deg: float,
    fov_deg: float = 35.0,
    aspect: float = 4 / 3,
    margin: float = 1.08,
) -> Camera:
    """A camera on a y-up orbit that fits a sphere (``centre``, ``radius``) in the frame.

    The distance makes the sphere tangent to the narrower field of view (times
    ``margin``), so the framing holds from every azimuth and elevation — a turntable
    keeps one scale throughout. ``aspect`` is width / height of the image.
    """
    half_v = math.radians(fov_deg) / 2
    half = min(half_v, math.atan(math.tan(half_v) * aspect))
    distance = radius * margin / math.sin(half)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    # The derivative of the direction by elevation is perpendicular to it, so the up
    # vector is well defined even looking straight down.
    up = np.array([-math.sin(el) * math.sin(az), math.cos(el), -math.sin(el) * math.cos(az)])
    centre = np.asarray(centre, np.float64)
    return Camera(eye=centre + distance * direction, target=centre, up=up, fov_deg=fov_deg)


def look_at_views(
    bounds_min: Sequence[float],
    bounds_max: Sequence[float],
    n_views: int,
    elevation_deg: float = 25.0,
    fov_deg: float = 35.0,
    aspect: float = 4 / 3,
) -> list[Camera]:
    """``n_views`` cameras evenly spaced in azimuth around a bounding box, each framing all of it."""
    lo, hi = np.asarray(bounds_min, np.float64), np.asarray(bounds_max, np.float64)
    centre, radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
    return [
        orbit_camera(centre, radius, 360.0 * i / n_views, elevation_deg, fov_deg, aspect)
        for i in range(n_views)
    ]


def framing_camera(
    meshes: Sequence[RenderMesh] | Scene,
    azimuth_deg: float = 30.0,
    elevation_deg: float = 25.0,
    fov_deg: float = 35.0,
    aspect: float = 4 / 3,
) -> Camera:
    """A camera at the given orbit angles that frames all ``meshes`` (their bounding sphere)."""
    scene = meshes if isinstance(meshes, Scene) else Scene(meshes)
    centre, radius = scene.bounding_sphere()
    return orbit_camera(centre, radius, azimuth_deg, elevation_deg, fov_deg, aspect)


def clearest_view(scene: Scene, cameras: Sequence[Camera], mesh: int, tolerance: float = 0.85) -> int:
    """Index of the first of ``cameras`` (in order of preference) that sees at least
    ``tolerance`` times as much of mesh ``mesh`` as the best of them (:meth:`Scene.visible_share`).

    The preferred view is kept unless another one shows the mesh markedly better, so
    previews stay comparable from grasp to grasp and turn only where the object is in the way.
    """
    if not cameras:
        raise ValueError("clearest_view needs at least one camera")
    shares = [scene.visible_share(camera, mesh) for camera in cameras]
    best = max(shares)
    return next(i for i, share in enumerate(shares) if share >= tolerance * best)


def clearest_views(scene: Scene, candidates: Sequence[Sequence[Camera]], mesh: int,
                   min_separation_deg: float = 60.0) -> list[Camera]:
    """One camera per view: the :func:`clearest_view` of that view's ``candidates`` (in order
    of preference) among those more than ``min_separation_deg`` from the views already
    chosen, seen from their target, since a second view close to the first shows nothing new."""
    chosen: list[Camera] = []
    directions: list[np.ndarray] = []
    for options in candidates:
        apart = []
        for camera in options:
            direction = unit(np.subtract(camera.eye, camera.target, dtype=np.float64))
            if all(direction @ d < math.cos(math.radians(min_separation_deg)) for d in directions):
                apart.append((camera, direction))
        camera, direction = apart[clearest_view(scene, [c for c, _ in apart], mesh)]
        chosen.append(camera)
        directions.append(direction)
    return chosen


def turntable(
    meshes: Sequence[RenderMesh],
    n_frames: int = 36,
    elevation_deg: float = 25.0,
    width: int = 640,
    height: int = 480,
    fov_deg: float = 35.0,
    background: RGB = (1.0, 1.0, 1.0),
) -> list[np.ndarray]:
    """``n_frames`` images ``[H, W, 3]`` uint8 of one full turn about +y, at a fixed scale."""
    scene = Scene(meshes)
    centre, radius = scene.bounding_sphere()
    return [
        scene.render(orbit_camera(centre, radius, 360.0 * i / n_frames, elevation_deg, fov_deg, width / height), width, height, background)
        for i in range(n_frames)
    ]


# -- colours --------------------------------------------------------------------------

# Heat ramp stops (position, sRGB): near-black violet -> purple -> red -> orange -> pale
# yellow. Luminance rises at every stop, so contact strength reads as brightness even
# in greyscale and for colour-blind viewers.
_HEAT_STOPS = np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
_HEAT_COLORS = np.array([
    [0.02, 0.01, 0.08],
    [0.25, 0.04, 0.42],
    [0.55, 0.12, 0.42],
    [0.85, 0.30, 0.20],
    [0.98, 0.62, 0.05],
    [0.99, 0.98, 0.65],
])

# One colour per hand part (palm, then index, middle, pinky, ring, thumb × 3 segments),
# far apart in hue or lightness so neighbouring segments stay distinguishable.
_PART_PALETTE = np.array([
    [0.90, 0.85, 0.75],  # palm
    [0.85, 0.15, 0.15], [0.95, 0.50, 0.10], [0.98, 0.85, 0.15],  # index
    [0.20, 0.65, 0.20], [0.55, 0.85, 0.30], [0.10, 0.45, 0.35],  # middle
    [0.15, 0.75, 0.80], [0.15, 0.35, 0.85], [0.45, 0.60, 0.98],  # pinky
    [0.45, 0.20, 0.75], [0.80, 0.45, 0.90], [0.90, 0.30, 0.60],  # ring
    [0.55, 0.30, 0.15], [0.35, 0.35, 0.35], [0.60, 0.60, 0.20],  # thumb
])


def heat_colors(values: np.ndarray) -> np.ndarray:
    """``[N]`` values in 0..1 (clipped) -> ``[N, 3]`` sRGB colours on a dark-to-bright heat ramp."""
    v = np.clip(np.asarray(values, np.float64).reshape(-1), 0.0, 1.0)
    return np.stack([np.interp(v, _HEAT_STOPS, _HEAT_COLORS[:, c]) for c in range(3)], axis=1)


def part_colors(labels: np.ndarray) -> np.ndarray:
    """``[V]`` part labels in 0..15 -> ``[V, 3]`` sRGB colours, one distinct colour per part."""
    return _PART_PALETTE[np.asarray(labels, np.int64)]


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB transfer function inverted: lighting adds up only in linear light."""
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear light to sRGB in 0..1 (values above 1 are clipped first)."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def to_uint8(c: np.ndarray) -> np.ndarray:
    """Colours in 0..1 (clipped) to 0..255."""
    return np.round(np.clip(c, 0.0, 1.0) * 255).astype(np.uint8)


# -- images ---------------------------------------------------------------------------

CAPTION_HEIGHT = 20
CAPTION_FONT_SIZE = 14


def contact_sheet(
    images: Sequence[np.ndarray],
    columns: int = 4,
    labels: Sequence[str] | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Tile ``[H, W, 3]`` uint8 images row by row into one ``[H', W', 3]`` uint8 sheet.

    Cells take the size of the largest image (smaller ones are centred); with
    ``labels`` each cell gets a caption strip underneath, in PIL's default font.
    """
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"{len(labels)} labels for {len(images)} images")
    columns = max(1, min(columns, len(images)))
    rows = -(-len(images) // columns)
    cell_h = max(im.shape[0] for im in images) + (CAPTION_HEIGHT if labels is not None else 0)
    cell_w = max(im.shape[1] for im in images)
    sheet = Image.new("RGB", (columns * cell_w, rows * cell_h), background)
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default(size=CAPTION_FONT_SIZE)
    for i, image in enumerate(images):
        x0, y0 = (i % columns) * cell_w, (i // columns) * cell_h
        h, w = image.shape[:2]
        sheet.paste(Image.fromarray(np.ascontiguousarray(image)), (x0 + (cell_w - w) // 2, y0))
        if labels is not None:
            text_w = draw.textlength(labels[i], font=font)
            draw.text((x0 + (cell_w - text_w) / 2, y0 + cell_h - CAPTION_HEIGHT + 3), labels[i], fill=(0, 0, 0), font=font)
    return np.asarray(sheet)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a ``[H, W, 3]`` uint8 image as PNG, atomically."""
    with atomic_write(path) as handle:
        Image.fromarray(_checked_image(image)).save(handle, format="PNG")


def write_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 12.0) -> None:
    """Write ``[H, W, 3]`` uint8 frames as a looping animated GIF, atomically."""
    if not frames:
        raise ValueError("write_gif needs at least one frame")
    pictures = [Image.fromarray(_checked_image(f)) for f in frames]
    with atomic_write(path) as handle:
        pictures[0].save(
            handle, format="GIF", save_all=True, append_images=pictures[1:],
            duration=max(1, round(1000 / fps)), loop=0,
        )


def _checked_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] uint8 image, got {image.dtype} {image.shape}")
    return np.ascontiguousarray(image)
