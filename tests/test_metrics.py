"""Grasp metrics checked on cases whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cgen_tool.measure import metrics, physics
from cgen_tool.hand.asset import load_builtin_asset


def box(extents: tuple[float, float, float], centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(centre)
    return mesh


def cube(side: float, centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    return box((side, side, side), centre)


@pytest.fixture(scope="module")
def rest_keypoints() -> np.ndarray:
    """The built-in hand's 21 rest keypoints ``[21, 3]`` in metres."""
    asset = load_builtin_asset()
    return np.concatenate([asset.joints, asset.vertices[asset.tip_vertices]])


# ------------------------------------------------------------------------ penetration


def test_overlapping_boxes_give_the_analytic_overlap():
    a = cube(0.04)
    b = cube(0.04, centre=(0.013, 0.007, -0.011))
    expected_cm3 = (4 - 1.3) * (4 - 0.7) * (4 - 1.1)
    volume = metrics.penetration_volume(a.vertices, a.faces, b.vertices, b.faces)
    assert volume == pytest.approx(expected_cm3, rel=0.05)


def test_box_inside_a_box_gives_the_inner_volume():
    outer = cube(0.06)
    inner = box((0.02, 0.03, 0.01), centre=(0.0032, -0.0041, 0.0107))
    volume = metrics.penetration_volume(outer.vertices, outer.faces, inner.vertices, inner.faces)
    assert volume == pytest.approx(2 * 3 * 1, rel=0.05)


def test_disjoint_boxes_give_zero():
    a = cube(0.04)
    b = cube(0.04, centre=(0.05, 0.01, 0.0))
    assert metrics.penetration_volume(a.vertices, a.faces, b.vertices, b.faces) == 0.0


def test_block_inside_test_matches_the_point_by_point_test():
    """Blocks far from the surface take their centre's answer; that must never change a point."""
    torus = trimesh.creation.torus(major_radius=0.03, minor_radius=0.011, major_sections=48, minor_sections=24)
    torus.apply_transform(trimesh.transformations.rotation_matrix(0.4, (1.0, 0.3, 0.0)))
    scene = metrics._raycasting_scene(torus)
    lo, hi = torus.bounds
    spacing = 0.0013
    axes = [np.arange(a + 0.0004, b, spacing) for a, b in zip(lo, hi)]   # ragged last blocks
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    wanted = grid[..., 0] + 0.5 * grid[..., 2] > -0.01
    blocks = metrics._inside_on_grid(scene, axes, spacing, wanted=wanted, block=4)
    points = metrics._inside_on_grid(scene, axes, spacing, wanted=wanted, block=1)
    assert np.array_equal(blocks, points)
    assert not blocks[~wanted].any()
    assert 0.2 < points.sum() / wanted.sum() < 0.8   # the surface really cuts the region


def test_open_meshes_are_refused():
    closed = cube(0.04)
    open_faces = closed.faces[1:]
    with pytest.raises(ValueError, match="watertight"):
        metrics.penetration_volume(closed.vertices, open_faces, closed.vertices, closed.faces)
    with pytest.raises(ValueError, match="watertight"):
        metrics.penetration_volume(closed.vertices, closed.faces, closed.vertices, open_faces)


# ---------------------------------------------------------------------------- contact


def test_touching_box_is_in_contact_and_distant_box_is_not():
    obj = cube(0.04)
    touching = cube(0.02, centre=(0.03, 0.0, 0.0))   # face at x = 0.02, on the object's face
    overlapping = cube(0.02, centre=(0.029, 0.0, 0.0))  # 1 mm inside
    distant = cube(0.02, centre=(0.04, 0.0, 0.0))    # 1 cm gap
    assert metrics.in_contact(touching.vertices, obj.vertices, obj.faces, tolerance=0.002)
    assert metrics.in_contact(overlapping.vertices, obj.vertices, obj.faces, tolerance=0.0)
    assert not metrics.in_contact(distant.vertices, obj.vertices, obj.faces, tolerance=0.002)
    assert not metrics.in_contact(distant.vertices, obj.vertices, obj.faces, tolerance=0.0)
    assert metrics.contact_distance(distant.vertices, obj.vertices, obj.faces) == pytest.approx(0.01, abs=1e-6)


def test_contact_ratio_counts_grasps():
    obj = cube(0.04)
    mesh = (obj.vertices, obj.faces)
    grasps = [
        (cube(0.02, centre=(0.029, 0.0, 0.0)).vertices, mesh),  # penetrating by 1 mm
        (cube(0.02, centre=(0.0315, 0.0, 0.0)).vertices, mesh),  # 1.5 mm gap
        (cube(0.02, centre=(0.04, 0.0, 0.0)).vertices, mesh),   # 1 cm gap
        (cube(0.02, centre=(0.0, 0.05, 0.0)).vertices, mesh),   # 2 cm gap
    ]
    assert metrics.contact_ratio(grasps, tolerance=0.0) == 0.25
    assert metrics.contact_ratio(grasps, tolerance=0.002) == 0.5
    assert metrics.contact_ratios(grasps) == {"contact_ratio": 0.25, "contact_ratio_2mm": 0.5}


# ------------------------------------------------------------------------- simulation


# These scenes are z-up, so their gravity is passed along -z.
Z_DOWN = (0.0, 0.0, -9.8)


def test_box_resting_on_a_floor_stays():
    floor = box((1.0, 1.0, 0.1), centre=(0.0, 0.0, -0.05))  # the static "hand", top face at z = 0
    obj = cube(0.05, centre=(0.0, 0.0, 0.025))
    # Bullet keeps shapes about their collision margins apart (1 mm each) and V-HACD's hull
    # is ~0.4 mm larger, so a box placed exactly on the floor settles ~2.4 mm higher.
    for steps in (35, 240):
        moved = physics.simulation_displacement(floor.vertices, floor.faces, obj.vertices, obj.faces, steps=steps,
                                                gravity=Z_DOWN)
        assert moved < 0.3


def test_friction_holds_a_box_on_a_slope():
    """At 30° a frictionless box would slide g·sin30°·t²/2 ≈ 5 cm in 35 steps; friction 3 holds it."""
    tilt = trimesh.transformations.rotation_matrix(math.radians(30.0), [1.0, 0.0, 0.0])
    slope = box((1.0, 1.0, 0.1), centre=(0.0, 0.0, -0.05)).apply_transform(tilt)
    obj = cube(0.05, centre=(0.0, 0.0, 0.025)).apply_transform(tilt)
    assert physics.simulation_displacement(slope.vertices, slope.faces, obj.vertices, obj.faces, gravity=Z_DOWN) < 0.5


@pytest.mark.parametrize(("steps", "g"), [(35, 9.8), (240, 9.8), (35, 4.9)])
def test_unsupported_box_falls_freely(steps: int, g: float):
    far_hand = cube(0.001, centre=(0.0, 0.0, 10.0))  # above the box, never reached
    obj = cube(0.05)
    seconds = steps / 240.0
    expected_cm = 0.5 * g * seconds**2 * 100.0
    moved = physics.simulation_displacement(
        far_hand.vertices, far_hand.faces, obj.vertices, obj.faces, steps=steps, gravity=(0.0, 0.0, -g),
    )
    assert moved == pytest.approx(expected_cm, rel=0.10)


def test_failed_simulation_counts_as_ten_cm():
    hand = cube(0.01)
    no_object = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    assert physics.simulation_displacement(hand.vertices, hand.faces, *no_object) == physics.FAILED_SIMULATION_CM


# -------------------------------------------------------------------------- diversity


def test_canonical_frame_of_the_rest_hand_is_the_hand_frame(rest_keypoints: np.ndarray):
    """The asset's rest hand already has its wrist at the origin, +x to middle1, palm -y."""
    canonical = metrics.canonical_keypoints(rest_keypoints[None])[0]
    assert np.allclose(canonical, rest_keypoints, atol=1e-6)


def test_identical_grasps_have_zero_entropy_and_size(rest_keypoints: np.ndarray):
    grasps = np.repeat(rest_keypoints[None], 20, axis=0)
    entropy, size = metrics.diversity(grasps)
    assert entropy == pytest.approx(0.0, abs=1e-12)
    assert size == pytest.approx(0.0, abs=1e-9)


def test_diversity_leaves_out_where_the_hand_is(rest_keypoints: np.ndarray):
    """One hand pose placed 30 ways around an object is one grasp shape, not 30."""
    rng = np.random.default_rng(3)
    turns = Rotation.random(30, random_state=rng).as_matrix()
    placed = np.einsum("nij,kj->nki", turns, rest_keypoints) + rng.normal(scale=0.1, size=(30, 1, 3))
    _, size = metrics.diversity(placed)
    assert size < 1e-4


def _separated_groups(rest_keypoints: np.ndarray, groups: int, spread_cm: float) -> np.ndarray:
    """``groups`` well-separated grasps, each as a pair ±``spread_cm`` apart on the pinky tip."""
    rng = np.random.default_rng(7)
    movable = [j for j in range(21) if j not in (0, 1, 4, 7)]  # joints outside the frame definition
    pairs = []
    for _ in range(groups):
        grasp = rest_keypoints.copy()
        grasp[movable] += rng.normal(scale=0.05, size=(len(movable), 3))
        for sign in (1.0, -1.0):
            member = grasp.copy()
            member[20, 2] += sign * spread_cm / 100.0
            pairs.append(member)
    return np.array(pairs)


def test_well_separated_groups_fill_every_cluster(rest_keypoints: np.ndarray):
    grasps = _separated_groups(rest_keypoints, groups=20, spread_cm=0.5)
    entropy, size = metrics.diversity(grasps)
    assert entropy == pytest.approx(math.log(20), abs=1e-9)
    assert size == pytest.approx(0.5, abs=1e-6)


def test_fewer_grasps_than_clusters_use_one_cluster_each(rest_keypoints: np.ndarray):
    grasps = _separated_groups(rest_keypoints, groups=3, spread_cm=1.0)[::2]  # 3 distinct grasps
    entropy, size = metrics.diversity(grasps)
    assert entropy == pytest.approx(math.log(3), abs=1e-9)
    assert size == pytest.approx(0.0, abs=1e-9)


def test_diversity_ignores_global_placement(rest_keypoints: np.ndarray):
    rng = np.random.default_rng(3)
    grasps = _separated_groups(rest_keypoints, groups=30, spread_cm=2.0)  # 60 grasps, 20 clusters
    grasps += rng.normal(scale=0.01, size=grasps.shape)
    rotations = Rotation.random(len(grasps), random_state=4).as_matrix()
    shifts = rng.normal(scale=0.5, size=(len(grasps), 1, 3))
    moved = np.einsum("nij,nkj->nki", rotations, grasps) + shifts
    assert metrics.diversity(moved) == pytest.approx(metrics.diversity(grasps), abs=1e-9)


# --------------------------------------------------------------------------- recovery


def test_epe_of_a_one_cm_shift_is_one():
    vertices = cube(0.04).vertices
    assert metrics.epe_cm(vertices + [0.01, 0.0, 0.0], vertices) == pytest.approx(1.0)


def test_f_score_identical_and_shifted_sets():
    points = np.random.default_rng(0).uniform(0.0, 0.01, size=(500, 3))  # within a 1 cm cube
    assert metrics.f_score(points, points, 0.005) == 1.0
    shifted = points + [0.02, 0.0, 0.0]
    assert metrics.f_score(shifted, points, 0.005) == 0.0
    assert metrics.f_score(points + [0.01, 0.0, 0.0], points, 0.015) == 1.0


def test_auc_bounds_and_a_middle_value():
    assert metrics.auc(np.zeros(100)) == 1.0
    assert metrics.auc(np.array([5.0, 7.0, 100.0])) == 0.0
    assert metrics.auc(np.full(10, 2.5)) == pytest.approx(0.5)
    assert metrics.auc(np.array([0.0, 5.0])) == pytest.approx(0.5)


def test_recovery_metrics_of_a_shifted_hand():
    asset = load_builtin_asset()
    gt = np.stack([asset.vertices, asset.vertices + [0.0, 0.0, 0.3]])  # a batch of two hands
    pred = gt + [0.01, 0.0, 0.0]
    result = metrics.recovery_metrics(pred, gt)
    assert result["epe"] == pytest.approx(1.0)
    assert result["auc"] == pytest.approx(0.8)
    assert result["f15mm"] == 1.0
    assert 0.0 <= result["f5mm"] < 1.0
    assert metrics.recovery_metrics(gt, gt) == {"epe": 0.0, "auc": 1.0, "f5mm": 1.0, "f15mm": 1.0}


# -------------------------------------------------------------------------- summarise


def test_summarise_pools_grasps_and_averages_objects():
    summary = metrics.summarise({
        "mug": {"simulation_displacement": [1.0, 3.0], "entropy": 2.0},
        "duck": {"simulation_displacement": [2.0, 2.0, 2.0, 2.0], "entropy": 3.0},
    })
    assert summary["mug"] == {"simulation_displacement": 2.0, "simulation_displacement_std": 1.0, "entropy": 2.0}
    overall = summary["overall"]
    assert overall["entropy"] == 2.5
    assert overall["simulation_displacement"] == 2.0
    assert overall["simulation_displacement_std"] == pytest.approx(math.sqrt(2 / 6))
    with pytest.raises(ValueError):
        metrics.summarise({"overall": {"entropy": 1.0}})


# ------------------------------------------------------------------------------ grasp type


@pytest.fixture(scope="module")
def posed_hands():
    """The built-in right hand flat (rest) and in the pinch pose preset: vertices, part
    labels and keypoints."""
    from cgen_tool.hand.model import HandModel
    from cgen_tool.hand.presets import load_pose

    hand = HandModel.builtin("right")
    out = {}
    for name, pose in (("flat", hand.zero_pose()), ("pinch", load_pose("pinch", hand))):
        posed = hand.skin(pose)
        out[name] = (posed.vertices[0].double().numpy(), hand.part_labels.numpy(), posed.keypoints[0].double().numpy())
    return out


def test_a_box_on_the_flat_palm_is_resting_on_an_open_palm(posed_hands):
    """The palm faces -y at rest: a box just under the palm (away from the thumb, on -z) touches the palm."""
    vertices, labels, keypoints = posed_hands["flat"]
    palm = vertices[labels == 0]
    centre = np.array([palm[:, 0].mean(), 0.0, palm[:, 2].mean() + 0.01])
    above = vertices[(np.abs(vertices[:, 0] - centre[0]) < 0.02) & (np.abs(vertices[:, 2] - centre[2]) < 0.015)]
    centre[1] = above[:, 1].min() - 0.001 - 0.01                       # its top 1 mm under the lowest vertex above it
    under = box((0.04, 0.02, 0.03), tuple(centre))
    kind = metrics.grasp_type(vertices, labels, keypoints, under.vertices, under.faces)
    assert kind.palm_contact and kind.fingers_extended and "thumb" not in kind.digits_in_contact
    assert kind.open_palm and not kind.thumb_opposition


def test_a_ball_between_thumb_and_index_tips_is_an_opposed_pinch(posed_hands):
    vertices, labels, keypoints = posed_hands["pinch"]
    thumb, index = keypoints[16], keypoints[17]
    gap = np.linalg.norm(thumb - index)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=max(gap / 2 - 0.004, 0.004))
    ball.apply_translation((thumb + index) / 2)
    kind = metrics.grasp_type(vertices, labels, keypoints, ball.vertices, ball.faces, tolerance=0.006)
    assert {"thumb", "index"} <= set(kind.digits_in_contact) and kind.thumb_opposition
    assert not kind.fingers_extended and not kind.open_palm and kind.fingers_in_contact >= 1
    far = trimesh.creation.icosphere(radius=0.01)
    far.apply_translation([0.0, 0.5, 0.0])
    nothing = metrics.grasp_type(vertices, labels, keypoints, far.vertices, far.faces)
    assert nothing.digits_in_contact == () and not nothing.palm_contact and not nothing.thumb_opposition


# ------------------------------------------------------------------ six-direction hold


def test_a_caged_box_is_held_in_every_direction_and_one_on_a_plate_only_downwards():
    """A closed shell around the object holds it whichever way gravity pulls; a plate under it
    holds it only against -y, one body or four, and the other runs stop once it has moved 2 cm."""
    held = cube(0.03)
    cage = cube(0.034)
    plate = box((0.1, 0.004, 0.1), (0.0, -0.017, 0.0))
    quarters = [box((0.05, 0.004, 0.05), (x, -0.017, z)) for x in (-0.025, 0.025) for z in (-0.025, 0.025)]
    parts = np.concatenate([np.full(len(q.vertices), k) for k, q in enumerate(quarters)])
    quartered = trimesh.util.concatenate(quarters)
    with physics.DropTest(held.vertices, held.faces) as drop:
        caged = physics.hold_test(drop, cage.vertices, cage.faces, None)
        resting = physics.hold_test(drop, plate.vertices, plate.faces, None)
        on_parts = physics.hold_test(drop, quartered.vertices, quartered.faces, parts)   # four static bodies
    assert caged.directions_held == 6 and all(caged.held.values())
    assert max(caged.displacement_cm.values()) < 0.5
    for rest in (resting, on_parts):
        assert rest.held_down and rest.directions_held == 1, rest.displacement_cm
        assert all(rest.displacement_cm[d] > physics.HOLD_LIMIT_CM for d in ("+y", "-x", "+x", "-z", "+z"))


def test_the_hold_tests_stand_in_of_part_hulls_gives_the_tests_verdicts_on_convex_parts():
    """With ``hulls`` each part is its convex hull, the stand-in the selection ranks by. Where the
    parts are convex already it must give the test's verdicts: a box walled in by six slabs 2 mm
    off its faces (six parts) is held every way, one on four quarter plates only along down."""
    held = cube(0.03)
    walls = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            size, centre = [0.042] * 3, [0.0] * 3
            size[axis], centre[axis] = 0.004, side * 0.019
            walls.append(box(tuple(size), tuple(centre)))
    quarters = [box((0.05, 0.004, 0.05), (x, -0.017, z)) for x in (-0.025, 0.025) for z in (-0.025, 0.025)]
    verdicts = {}
    with physics.DropTest(held.vertices, held.faces) as drop:
        for name, pieces in (("walled", walls), ("on plates", quarters)):
            parts = np.concatenate([np.full(len(q.vertices), k) for k, q in enumerate(pieces)])
            hand = trimesh.util.concatenate(pieces)
            verdicts[name] = {stand_in: physics.hold_test(drop, hand.vertices, hand.faces, parts, stand_in=stand_in)
                              for stand_in in (False, True)}
    assert all(test.directions_held == 6 for test in verdicts["walled"].values()), verdicts["walled"]
    for test in verdicts["on plates"].values():
        assert test.held_down and test.directions_held == 1, test.displacement_cm


def test_a_pinch_from_both_sides_holds_every_way_and_a_press_from_one_pushes_the_object_out():
    """The static hand grips by interpenetration alone, and the engine sees contact about 2.3 mm
    before the surfaces meet (docs/architecture.md): slabs 1 mm off two opposite faces of a
    4 x 6 x 4 cm box, or 1 mm into them, hold it whichever way gravity pulls, as one body or as
    two, while with no gravity at all one slab pressed 1 mm into a face, or even 1 mm off it,
    pushes the box away; 3 mm off, it does not (the hold test's contact correction)."""
    held = box((0.04, 0.06, 0.04))
    slab = lambda side, into_mm: box((0.01, 0.03, 0.03), (side * (0.025 - into_mm / 1000), 0.0, 0.0))  # noqa: E731
    with physics.DropTest(held.vertices, held.faces) as drop:
        pinched = {}
        for into_mm in (-1.0, 1.0):
            slabs = [slab(-1, into_mm), slab(1, into_mm)]
            pinch = trimesh.util.concatenate(slabs)
            parts = np.concatenate([np.full(len(s.vertices), k) for k, s in enumerate(slabs)])
            for bodies, labels in ((1, None), (2, parts)):
                pinched[into_mm, bodies] = physics.hold_test(drop, pinch.vertices, pinch.faces, labels).directions_held
        pushed = {mm: drop.displacements(slab(1, mm).vertices, slab(1, mm).faces, [(0.0, 0.0, 0.0)], (240,),
                                         contact_erp=physics.HOLD_CONTACT_ERP)[0][0] for mm in (1.0, -1.0, -3.0)}
    assert set(pinched.values()) == {6}, pinched
    assert pushed[1.0] > 1.0 and pushed[-1.0] > 1.0 and pushed[-3.0] < 0.1, pushed


def test_a_run_stops_once_the_object_has_moved_too_far_and_one_hand_serves_every_direction():
    """Pulled off the plate, the object passes 2 cm by the first check and nothing more is
    simulated; dropping it along several directions into one hand gives what separate runs give."""
    held, plate = cube(0.03), box((0.1, 0.004, 0.1), (0.0, -0.017, 0.0))
    up, down = (0.0, 9.8, 0.0), (0.0, -9.8, 0.0)
    with physics.DropTest(held.vertices, held.faces) as drop:
        readings = drop.displacement(plate.vertices, plate.faces, (24, 48, 72, 96), up, stop_above=2.0)
        runs = drop.displacements(plate.vertices, plate.faces, [down, up], (12, 35))
        alone = [drop.displacement(plate.vertices, plate.faces, (12, 35), g) for g in (down, up)]
    assert readings[0] > 2.0 and np.isnan(readings[1:]).all()
    assert runs == alone
    assert runs[0][1] < 0.5 < runs[1][1]


def test_wrench_quality_is_positive_only_for_force_closure():
    """Contacts on all six faces of a cube hold it against any wrench; contacts on one face,
    or on two opposite faces without friction, do not."""
    centre = np.zeros(3)
    faces = {f"face{k}": (np.array([axis * 0.02]) + offset, np.array([axis]))
             for k, axis in enumerate(np.vstack([np.eye(3), -np.eye(3)]))
             for offset in [np.zeros(3)]}
    spread = {name: (np.concatenate([p + d for d in ([0, 0.005, 0.005], [0, -0.005, -0.005], [0.005, 0, -0.005])]),
                     np.repeat(n, 3, 0)) for name, (p, n) in faces.items()}
    enclosing = metrics.wrench_quality(spread, centre, 0.03, friction=0.5)
    one_side = metrics.wrench_quality({"face0": spread["face0"]}, centre, 0.03, friction=0.5)
    pinch = {k: spread[k] for k in ("face0", "face3")}                  # +x and -x faces
    frictionless = metrics.wrench_quality(pinch, centre, 0.03, friction=0.0)
    assert enclosing > 0.1 and one_side == 0.0 and frictionless == 0.0
    assert metrics.wrench_quality(pinch, centre, 0.03, friction=1.0) > 0.0     # friction closes a two-sided pinch
    assert metrics.wrench_quality({}, centre, 0.03) == 0.0


def test_a_hand_of_one_body_touches_at_four_points_and_one_body_per_part_at_every_part():
    """Bullet keeps one manifold of at most four contact points between two bodies: six plates
    pressed 0.5 mm into the sides of a box touch it at four points as one static body, and each
    at its own points as six (``physics.static_hand`` with a part per plate)."""
    held = box((0.04, 0.06, 0.04))
    plates, parts = [], []
    for k, (side, y) in enumerate((s, y) for s in (-1, 1) for y in (-0.02, 0.0, 0.02)):
        plate = box((0.004, 0.012, 0.02), (side * (0.02 + 0.002 - 0.0005), y, 0.0))
        plates.append(plate)
        parts.append(np.full(len(plate.vertices), k))
    hand = trimesh.util.concatenate(plates)
    pybullet = physics._pybullet()
    touched = {}
    with physics.DropTest(held.vertices, held.faces) as drop:
        for name, labels in (("one", None), ("parts", np.concatenate(parts))):
            client = pybullet.connect(pybullet.DIRECT)
            try:
                bodies = physics.static_hand(pybullet, client, hand.vertices, hand.faces, labels)
                shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=drop.decomposed,
                                                      meshScale=drop.scale.tolist(), physicsClientId=client)
                body = pybullet.createMultiBody(baseMass=1.0, baseCollisionShapeIndex=shape,
                                                basePosition=drop.com.tolist(), physicsClientId=client)
                pybullet.performCollisionDetection(physicsClientId=client)
                points = pybullet.getContactPoints(bodyA=body, physicsClientId=client)
                plates_touched = {(p[6][0] > 0, round(p[6][1] / 0.02)) for p in points}   # (side, row)
                touched[name] = (len(bodies), len(points), len({p[2] for p in points}), len(plates_touched))
            finally:
                pybullet.disconnect(physicsClientId=client)
    assert touched["one"][:3] == (1, 4, 1) and touched["one"][3] <= 4, touched     # two plates or more untouched
    assert touched["parts"][0] == 6 and touched["parts"][2] == 6 and touched["parts"][3] == 6, touched
    assert touched["parts"][1] > 4, touched
