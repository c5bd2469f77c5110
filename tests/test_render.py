"""Headless renderer: geometry of the image (silhouettes, depth order) and its shading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from cgen_tool.render import scene as R
from cgen_tool.hand.model import HandModel

WHITE = np.array([255, 255, 255])
W, H = 640, 480


def sphere(radius: float = 1.0, centre=(0.0, 0.0, 0.0), **kwargs) -> R.RenderMesh:
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return R.RenderMesh(mesh.vertices + np.asarray(centre), mesh.faces, **kwargs)


def foreground(image: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool: pixels that differ from the white background."""
    return np.any(image != WHITE, axis=-1)


def front_camera(distance: float = 5.0, fov: float = 35.0) -> R.Camera:
    return R.Camera(eye=(0.0, 0.0, distance), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=fov)


def test_sphere_silhouette_matches_projected_disc():
    distance, fov = 5.0, 35.0
    image = R.render([sphere()], front_camera(distance, fov), W, H)
    focal = 0.5 * H / math.tan(math.radians(fov) / 2)
    # The silhouette of a sphere on the optical axis is a disc of radius f * tan(asin(r / d)).
    expected = math.pi * (focal * math.tan(math.asin(1.0 / distance))) ** 2
    assert foreground(image).sum() == pytest.approx(expected, rel=0.02)


def test_sphere_centre_is_brighter_than_its_limb():
    image = R.render([sphere()], front_camera(), W, H).astype(float)
    mask = foreground(image)
    cols, rows = np.nonzero(mask[H // 2])[0], np.nonzero(mask[:, W // 2])[0]
    centre = image[H // 2, W // 2].mean()
    # the key light sits at the camera's upper left: those limbs get some of it, the others none
    lit = [image[H // 2, cols.min() + 2], image[rows.min() + 2, W // 2]]
    unlit = [image[H // 2, cols.max() - 2], image[rows.max() - 2, W // 2]]
    assert all(centre > limb.mean() + 10 for limb in lit)
    assert all(centre > limb.mean() + 50 for limb in unlit)
    # smooth shading: no pixel-to-pixel jumps across the facets of the icosphere
    row = image[H // 2, cols.min() + 3: cols.max() - 3].mean(axis=1)
    assert np.abs(np.diff(row)).max() < 8


def test_vertex_and_base_colours_appear():
    red = R.render([sphere(base_color=(0.9, 0.1, 0.1))], front_camera(), W, H).astype(int)
    px = red[foreground(red)]
    assert np.all(px[:, 0] > px[:, 1] + 40) and np.all(px[:, 0] > px[:, 2] + 40)

    mesh = sphere()
    colors = np.zeros((len(mesh.vertices), 3))
    colors[:, 2] = 1.0                                   # pure blue per vertex beats the base colour
    blue = R.render([R.RenderMesh(mesh.vertices, mesh.faces, colors, base_color=(1, 0, 0))], front_camera(), W, H).astype(int)
    centre = blue[H // 2, W // 2]
    assert centre[2] > centre[0] + 100 and centre[2] > centre[1] + 100


def test_nearer_mesh_occludes_farther_one():
    def centre_pixel(red_z: float, blue_z: float) -> np.ndarray:
        red = sphere(0.5, (0, 0, red_z), base_color=(1, 0, 0))
        blue = sphere(0.5, (0, 0, blue_z), base_color=(0, 0, 1))
        return R.render([red, blue], front_camera(6.0), W, H)[H // 2, W // 2].astype(int)

    near_red = centre_pixel(1.0, -1.0)
    assert near_red[0] > near_red[2] + 100
    near_blue = centre_pixel(-1.0, 1.0)
    assert near_blue[2] > near_blue[0] + 100


def test_background_shows_where_nothing_is_hit():
    image = R.render([sphere(0.1)], front_camera(), W, H, background=(0.0, 0.5, 0.0))
    assert tuple(image[0, 0]) == (0, 128, 0)


@pytest.fixture(scope="module")
def posed_hand() -> R.RenderMesh:
    hand = HandModel.builtin("right")
    angles = torch.zeros(1, 15, 3)
    angles[..., 0] = 0.5                                   # every finger joint flexed ~30°
    pose = hand.project_to_limits(hand.pose_from_angles(torch.zeros(1, 3), angles))
    vertices = hand.skin(pose).vertices[0].detach().numpy()
    return R.RenderMesh(vertices, hand.faces.numpy(), R.part_colors(hand.part_labels.numpy()))


def test_posed_hand_fills_a_sensible_part_of_the_frame(posed_hand):
    for azimuth, elevation in [(0, 80), (90, 20), (210, -40)]:
        mask = foreground(R.render([posed_hand], R.framing_camera([posed_hand], azimuth, elevation), W, H))
        assert 0.05 < mask.mean() < 0.6
        # framed: nothing is cut off at the borders
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def test_look_at_views_frame_the_box_from_every_side(posed_hand):
    lo, hi = posed_hand.vertices.min(0), posed_hand.vertices.max(0)
    cameras = R.look_at_views(lo, hi, 4)
    assert len(cameras) == 4
    scene = R.Scene([posed_hand])
    for camera in cameras:
        mask = foreground(scene.render(camera, 320, 240))
        assert mask.mean() > 0.02
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def test_orbit_camera_looking_straight_down_is_well_defined():
    camera = R.orbit_camera((0, 0, 0), 1.0, azimuth_deg=0, elevation_deg=90)
    forward, right, up = camera.basis()
    assert np.allclose(forward, [0, -1, 0], atol=1e-9)
    assert abs(np.dot(up, forward)) < 1e-9


def test_turntable_turns_at_a_fixed_scale(posed_hand):
    frames = R.turntable([posed_hand], n_frames=4, width=160, height=120)
    assert len(frames) == 4 and all(f.shape == (120, 160, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[1])


def test_heat_colors_rise_monotonically_in_luminance():
    colors = R.heat_colors(np.linspace(0, 1, 257))
    luminance = R.srgb_to_linear(colors) @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) > 0)
    assert luminance[0] < 0.02 and luminance[-1] > 0.8
    assert np.array_equal(R.heat_colors(np.array([-1.0, 2.0])), R.heat_colors(np.array([0.0, 1.0])))


def test_part_colors_are_sixteen_distinct_colours():
    colors = R.part_colors(np.arange(16))
    assert colors.shape == (16, 3)
    gaps = np.linalg.norm(colors[:, None] - colors[None], axis=-1)[~np.eye(16, dtype=bool)]
    assert gaps.min() > 0.15


def test_contact_sheet_tiles_and_captions():
    a = np.zeros((40, 60, 3), np.uint8)
    b = np.full((30, 50, 3), 100, np.uint8)
    sheet = R.contact_sheet([a, b, a], columns=2)
    assert sheet.shape == (80, 120, 3) and sheet.dtype == np.uint8
    assert np.all(sheet[:40, :60] == 0) and np.all(sheet[80 // 2 + 20:, 60:] == 255)  # empty cell is background
    captioned = R.contact_sheet([a, b], columns=2, labels=["grasp 1", "grasp 2"])
    assert captioned.shape == (40 + R.CAPTION_HEIGHT, 120, 3)
    strip = captioned[40:]
    assert (strip < 128).any()                                  # some dark caption text
    with pytest.raises(ValueError):
        R.contact_sheet([a, b], labels=["only one"])


def test_png_and_gif_round_trip(tmp_path):
    frames = [np.full((24, 32, 3), v, np.uint8) for v in (0, 128, 255)]
    R.write_png(tmp_path / "out" / "frame.png", frames[1])
    assert np.array_equal(np.asarray(Image.open(tmp_path / "out" / "frame.png").convert("RGB")), frames[1])
    R.write_gif(tmp_path / "turn.gif", frames, fps=10)
    with Image.open(tmp_path / "turn.gif") as gif:
        assert gif.n_frames == 3 and gif.info["duration"] == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "turn.gif"]   # no temp files left


def test_write_png_rejects_float_images(tmp_path):
    with pytest.raises(ValueError):
        R.write_png(tmp_path / "bad.png", np.zeros((4, 4, 3), np.float32))
    assert not list(tmp_path.iterdir())


def test_render_mesh_refuses_out_of_range_faces():
    with pytest.raises(ValueError):
        R.RenderMesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def wall_in_front_of(direction, distance: float, half_size: float) -> R.RenderMesh:
    """A thin square plate facing ``direction``, ``distance`` from the origin along it."""
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    box = trimesh.creation.box(extents=(2 * half_size, 2 * half_size, 0.02))
    z = np.array([0.0, 0.0, 1.0])
    box.apply_transform(trimesh.geometry.align_vectors(z, direction))
    return R.RenderMesh(box.vertices + distance * direction, box.faces)


def test_visible_share_counts_what_other_meshes_hide():
    ball = sphere(0.5)
    alone = R.Scene([ball])
    behind = R.Camera(eye=(0, 0, -6), target=(0, 0, 0))
    assert alone.visible_share(front_camera(6.0), 0) == 1.0       # its own far side does not hide it
    walled = R.Scene([ball, wall_in_front_of((0, 0, 1), 1.5, 1.0)])
    assert walled.visible_share(front_camera(6.0), 0) == 0.0
    assert walled.visible_share(behind, 0) == 1.0


def test_clearest_view_keeps_the_preferred_view_unless_it_is_hidden():
    blocked, clear = front_camera(6.0), R.Camera(eye=(6, 0, 0), target=(0, 0, 0))
    walled = R.Scene([sphere(0.5), wall_in_front_of((0, 0, 1), 1.5, 1.0)])
    assert R.clearest_view(walled, [blocked, clear], mesh=0) == 1
    assert R.clearest_view(walled, [clear, blocked], mesh=0) == 0
    open_scene = R.Scene([sphere(0.5)])
    assert R.clearest_view(open_scene, [blocked, clear], mesh=0) == 0


def test_previews_turn_away_from_an_object_hiding_the_hand():
    from cgen_tool.results.folder import PREVIEW_AZIMUTHS, PREVIEW_ELEVATION, preview_cameras

    az, el = math.radians(PREVIEW_AZIMUTHS[0]), math.radians(PREVIEW_ELEVATION)
    towards_first_view = (math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az))
    scene = R.Scene([wall_in_front_of(towards_first_view, 1.2, 0.8), sphere(0.5)])
    preferred = R.framing_camera(scene, PREVIEW_AZIMUTHS[0], PREVIEW_ELEVATION)
    assert scene.visible_share(preferred, 1) < 0.3
    cameras = preview_cameras(scene, hand_mesh=1)
    assert len(cameras) == 2
    assert all(scene.visible_share(camera, 1) > 0.8 for camera in cameras)
    centre, _ = scene.bounding_sphere()
    first, second = (np.subtract(c.eye, centre) / np.linalg.norm(np.subtract(c.eye, centre)) for c in cameras)
    assert first @ second < math.cos(math.radians(50))           # still two different sides


def test_sample_views_show_where_each_hand_touches():
    from cgen_tool.core.types import Grasp, ObjectMesh
    from cgen_tool.hand.model import hands_by_side
    from cgen_tool.results.folder import sample_views
    from exporters.looks import PAIR_CONTACT

    hand = HandModel.builtin("right")
    hand_for = hands_by_side(hand)

    def grasp(side: str, trans=(0.0, 0.0, 0.0)) -> Grasp:
        return Grasp(side, np.zeros(48), hand.asset.shape_space.default.copy(), np.array(trans), sample=0)

    def share(image: np.ndarray, tone) -> float:
        return float(np.mean(np.all(np.abs(image.astype(int) - 255 * np.array(tone)) < 60, axis=-1)))

    box = trimesh.creation.box((0.1, 0.03, 0.1))   # through the palms of both hands at rest
    obj = ObjectMesh("box", np.asarray(box.vertices), np.asarray(box.faces))
    pair = [grasp("right"), grasp("left")]
    assert len(sample_views(obj, pair, hand_for, (160, 120))) == 2
    views = sample_views(obj, pair, hand_for, (160, 120), show_touch=True)
    assert len(views) == 4                          # and the object alone from each hand's side
    alone = views[2:]
    assert max(share(v, PAIR_CONTACT["right"]) for v in alone) > 0.001
    assert max(share(v, PAIR_CONTACT["left"]) for v in alone) > 0.01
    away = sample_views(obj, [grasp("right", (0.5, 0.0, 0.0))], hand_for, (160, 120), show_touch=True)
    assert len(away) == 3 and share(away[2], PAIR_CONTACT["right"]) == 0.0
