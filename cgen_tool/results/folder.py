"""One object's results folder: what `generate` and `batch` write, and `eval` reads.

    <out>/<object>/object.obj        the object, metres (scene frame, Y-up)
                   grasps.json       parameters in MANO layout (exporters.params)
                   stage.usda        the USD stage (all samples as variants), referencing
                   <object>.usda     the object's own layer
                   shot.usda, samples/sample_NNN.usda
                                     optional: stages that each select one sample
                   sample_NNN.glb    optional: animated glTF, one per one-hand sample
                   hand_000.obj ...  each posed hand mesh (a two-hand sample's: hand_NNN_right.obj
                                     and hand_NNN_left.obj)
                   preview.png       a contact sheet: every sample from two views
                   contact.png       the first sample's contact map as a heat map
                   turntable.gif     optional, the first sample turning

The folder is assembled under a temporary name and renamed when complete, so a folder
with the final name is always whole: resuming a batch skips it, and an interrupted
object leaves nothing behind but its temporary folder, removed on the next run. An
earlier folder of the same name is moved aside before the new one takes its name, and
put back if that fails, so it is replaced whole or kept whole; only a results folder
(one holding a cgen-tool ``grasps.json``) is ever replaced: a user's file, a foreign
folder, a device or a link at that name is an error, and is left as it was.

Nothing is published that a user could not use: the object and every posed hand must be
finite, and each hand within reach of the object (:func:`check_publishable`).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cgen_tool.render import scene as render
from cgen_tool.core.atomic import atomic_write, ensure_writable_dir
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import Grasp, ObjectMesh, sample_groups
from cgen_tool.hand.model import HandModel, HandPose

OBJECT_FILE = "object.obj"
GRASPS_FILE = "grasps.json"
OBJECT_COLOR = (0.62, 0.66, 0.72)
STAGE_FORMATS = ("usda", "usdc")
PARTIAL_SUFFIX = ".partial"
REPLACED_SUFFIX = ".replaced"
# Preview views: orbit azimuths of the two preferred views (opposite sides), and their elevation.
PREVIEW_AZIMUTHS = (35.0, 215.0)
PREVIEW_ELEVATION = 25.0
# How far from the object's bounding box a hand may be and still be published (metres).
MAX_REACH_M = 1.0
# The contact picture colours vertices: a coarse object (a box of 12 triangles) is drawn split
# into edges of at most this share of its size, so that the colours show where the contact is.
CONTACT_EDGE_SHARE = 1 / 80


@dataclass(frozen=True)
class ExportOptions:
    """What to write besides the parameters and the object."""

    export_preset: str = "blender"
    stage_format: str = "usda"
    mesh_format: str = "obj"
    previews: bool = True
    turntable: bool = False
    preview_size: tuple[int, int] = (320, 240)
    exporters: tuple[str, ...] = ()     # plugin exporters by name (exporters.plugins), run after the built-in files
    fps: float | None = None            # the stage's timeline; None: the export preset's value
    approach_frames: int | None = None
    hold_frames: int | None = None
    lift_frames: int | None = None      # hand and object rise together after the grasp; None: the preset's (0)
    joint_names: str | None = None      # a naming preset (presets/export/naming/); None: the export preset's
    sample_stages: bool = False         # also shot.usda and samples/sample_NNN.usda, one sample each
    animated_glb: bool = False          # also sample_NNN.glb: the object, the rigged hand and its animation
    provenance: dict = field(default_factory=dict)   # model, seed, settings: recorded in grasps.json and the stage


def check_options(options: ExportOptions) -> None:
    """Fail before any work on an unknown preset or format."""
    from exporters.mesh import SUPPORTED_SUFFIXES
    from exporters.plugins import load_exporter

    from cgen_tool.core.presets import load_preset

    if f".{options.mesh_format}" not in SUPPORTED_SUFFIXES:
        raise CgenError(f"unknown mesh format '{options.mesh_format}' (known: {', '.join(s[1:] for s in SUPPORTED_SUFFIXES)})")
    if options.stage_format not in STAGE_FORMATS:
        raise CgenError(f"unknown stage format '{options.stage_format}' (known: {', '.join(STAGE_FORMATS)})")
    from exporters.animation import resolve_settings

    load_preset("export", options.export_preset)
    resolve_settings(options.export_preset, options.fps, options.approach_frames, options.hold_frames,
                     options.lift_frames, options.joint_names)
    for name in options.exporters:
        load_exporter(name)


def sample_meshes(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                  show_touch: bool = False, posed: list[HandPose] | None = None) -> list[render.RenderMesh]:
    """The object and the hands of one sample (one, or a two-hand pair: each in its side's tone).

    With ``show_touch`` the object is drawn finely subdivided and coloured where each hand
    touches it (fading out at the metrics' 2 mm, :func:`cgen_tool.measure.touch.touch_weights`;
    red, or a pair's right red and left blue): the solved contact, where :func:`contact_image`
    shows the predicted one. ``posed``: the grasps' skinned hands, when the caller has them."""
    from cgen_tool.measure.touch import touch_weights
    from exporters.looks import CONTACT_RED, OBJECT_GREY, PAIR_CONTACT

    posed = posed or [hand_for(g.side).skin_grasp(g) for g in grasps]
    vertices = [p.vertices[0].numpy() for p in posed]
    meshes = [render.RenderMesh(v, hand_for(g.side).faces.numpy(),
                                base_color=render.SKIN_COLOR if len(grasps) == 1 else render.HAND_COLORS[g.side])
              for v, g in zip(vertices, grasps)]
    if not show_touch:
        return [render.RenderMesh(obj.vertices, obj.faces, base_color=OBJECT_COLOR)] + meshes
    fine = _subdivided(obj)
    colours = np.tile(np.asarray(OBJECT_GREY), (len(fine.vertices), 1))
    for v, g in zip(vertices, grasps):
        touch = touch_weights(np.asarray(fine.vertices, np.float64), np.asarray(v, np.float64),
                              hand_for(g.side).faces.numpy())
        tone = np.array(CONTACT_RED if len(grasps) == 1 else PAIR_CONTACT[g.side])
        colours = (1.0 - touch[:, None]) * colours + touch[:, None] * tone
    return [render.RenderMesh(fine.vertices, fine.faces, colors=colours, base_color=OBJECT_COLOR)] + meshes


def _subdivided(obj: ObjectMesh) -> ObjectMesh:
    """``obj`` with no edge longer than :data:`CONTACT_EDGE_SHARE` of its size, so that colour
    painted on its vertices shows on coarse meshes (a 12-triangle box) too."""
    import trimesh

    edge_m = float(np.ptp(np.asarray(obj.vertices), axis=0).max()) * CONTACT_EDGE_SHARE
    return ObjectMesh(obj.name, *trimesh.remesh.subdivide_to_size(obj.vertices, obj.faces, edge_m, max_iter=12))


def sample_views(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                 size: tuple[int, int] = (320, 240), show_touch: bool = False) -> list[np.ndarray]:
    """Pictures of one sample: a hand from opposite sides (:func:`preview_cameras`), a two-hand
    pair from the body's side (:func:`pair_cameras`). With ``show_touch`` (as for
    :func:`sample_meshes`) the object follows alone, seen from each hand's side, so that the
    contact the hands cover shows: three pictures of a hand, four of a pair."""
    posed = [hand_for(g.side).skin_grasp(g) for g in grasps]
    meshes = sample_meshes(obj, grasps, hand_for, show_touch, posed)
    scene = render.Scene(meshes)
    if len(grasps) == 2:
        cameras = pair_cameras(scene, np.stack([p.joint_positions[0, 0].numpy() for p in posed]))
    else:
        cameras = preview_cameras(scene, hand_mesh=1)
    views = [scene.render(camera, *size) for camera in cameras]
    if show_touch:
        alone = render.Scene(meshes[:1])
        centre = alone.bounding_sphere()[0]
        for hand in meshes[1:]:
            towards = np.mean(hand.vertices, axis=0) - centre
            towards = towards / max(float(np.linalg.norm(towards)), 1e-9)
            azimuth, elevation = np.degrees(np.arctan2(towards[0], towards[2])), np.degrees(np.arcsin(towards[1]))
            views.append(alone.render(render.framing_camera(alone, azimuth, elevation), *size))
    return views


def preview_cameras(scene: render.Scene, hand_mesh: int) -> list[render.Camera]:
    """Two views of a grasp from opposite sides, each turned in azimuth (45° steps, nearest
    first) where the object hides the hand."""
    centre, radius = scene.bounding_sphere()
    candidates = [[render.orbit_camera(centre, radius, azimuth + step, PREVIEW_ELEVATION)
                   for step in (0.0, 45.0, -45.0, 90.0, -90.0)] for azimuth in PREVIEW_AZIMUTHS]
    return render.clearest_views(scene, candidates, hand_mesh)


def pair_cameras(scene: render.Scene, wrists: np.ndarray, fov_deg: float = 35.0) -> list[render.Camera]:
    """Two views of a two-hand sample from the body's side, where its two ``wrists [2, 3]``
    are: a little above, and from below (where hands carrying from beneath are seen)."""
    centre, radius = scene.bounding_sphere()
    body = np.mean(wrists, axis=0) - centre
    body[1] = 0.0
    body = body / max(float(np.linalg.norm(body)), 1e-9)
    distance = radius * 1.05 / np.sin(np.radians(fov_deg) / 2)
    up = np.array([0.0, 1.0, 0.0])
    views = [body + 0.45 * up, body - 0.8 * up]
    return [render.Camera(eye=centre + distance * v / np.linalg.norm(v), target=centre, up=up, fov_deg=fov_deg)
            for v in views]


def preview_sheet(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel],
                  size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """Every sample from two views, side by side: two samples to a row of four cells."""
    images, labels = [], []
    for k, group in enumerate(sample_groups(grasps)):
        members = [grasps[i] for i in group]
        views = sample_views(obj, members, hand_for, size)
        images += views
        labels += [f"sample {k} ({' and '.join(g.side for g in members)})"] * len(views)
    return render.contact_sheet(images, columns=4, labels=labels)


def contact_image(obj: ObjectMesh, grasps: list[Grasp], size: tuple[int, int] = (480, 360)) -> np.ndarray | None:
    """The object coloured by the first sample's contact map, from two views (a heat map; a
    two-hand pair's by hand, right red and left blue); None without maps."""
    from exporters.looks import hand_contacts, object_colors

    if not any(g.maps is not None for g in grasps):
        return None
    obj = _subdivided(obj)
    contacts = hand_contacts(obj, grasps)
    pair = len(contacts) == 2
    colours = object_colors(obj, grasps) if pair else render.heat_colors(next(iter(contacts.values())))
    scene = render.Scene([render.RenderMesh(obj.vertices, obj.faces, colors=colours)])
    views = [scene.render(render.framing_camera(scene, az, PREVIEW_ELEVATION), *size) for az in PREVIEW_AZIMUTHS]
    title = "contact: right hand red, left blue" if pair else "contact map"
    return render.contact_sheet(views, columns=2, labels=[title, f"{title} (back)"])


def output_name(path: str | Path) -> str:
    """The results-folder name of an object file: its stem, if that can name a folder of its own."""
    return check_output_name(Path(path).stem, str(path))


def check_output_name(name: str, source: str) -> str:
    """``name`` if it names a folder of its own in the output: not empty, ``.``, ``..``, hidden
    (the tool's temporary names are hidden) or a path."""
    if not name or name.startswith(".") or "/" in name or "\0" in name:
        raise CgenError(f"{source}: '{name}' cannot name a results folder; rename the file")
    return name


def is_results_folder(path: Path) -> bool:
    """Whether ``path`` is a real folder holding a cgen-tool grasp file: one the tool wrote."""
    from exporters.params import FORMAT

    grasps = path / GRASPS_FILE
    if path.is_symlink() or not path.is_dir() or grasps.is_symlink() or not grasps.is_file():
        return False
    try:
        with grasps.open("rb") as handle:
            return f'"format": "{FORMAT}"'.encode() in handle.read(256)
    except OSError:
        return False


def check_replaceable(path: Path) -> None:
    """Refuse to move aside anything at ``path`` but a results folder of the tool's own (before
    the work that would go into it, and again before the rename)."""
    if (path.exists() or path.is_symlink()) and not is_results_folder(path):
        kind = ("a link" if path.is_symlink() else "a folder that is not a cgen-tool results folder"
                if path.is_dir() else "a file" if path.is_file() else "a device or special file")
        raise CgenError(f"{path}: is {kind}; it is left as it is: move it away or choose another --out")


def _remove_leftover(path: Path) -> None:
    """Remove a temporary folder of an earlier, interrupted run (ours: a real folder)."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise CgenError(f"{path}: is not a folder cgen-tool made; move it away")
    shutil.rmtree(path, ignore_errors=True)


def check_publishable(obj: ObjectMesh, grasps: list[Grasp], hand_for: Callable[[str], HandModel]) -> None:
    """One-line :class:`CgenError` unless the object and every posed hand are finite and
    each hand is within reach of the object (:data:`MAX_REACH_M` beyond its bounding box,
    or twice its size for a large object): NaNs from a degenerate pose and a hand
    kilometres away are caught here, before any file is written."""
    vertices = np.asarray(obj.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        raise CgenError(f"{obj.source or obj.name}: the object has NaN or infinite vertices")
    low, high = vertices.min(0), vertices.max(0)
    reach = max(MAX_REACH_M, 2.0 * float(np.linalg.norm(high - low)))
    for k, grasp in enumerate(grasps):
        hand = hand_for(grasp.side)
        hand.check_fits(grasp, f"grasp {k}")
        if hand.faces.numel() == 0:
            raise CgenError(f"grasp {k}: the {grasp.side} hand model has no faces")
        posed = hand.skin_grasp(grasp).vertices[0].double().numpy()
        if not np.isfinite(posed).all():
            raise CgenError(f"grasp {k}: the posed hand has NaN or infinite vertices (pose or shape out of range)")
        gap = np.maximum(0.0, np.maximum(posed.min(0) - high, low - posed.max(0)))
        if float(np.linalg.norm(gap)) > reach:
            raise CgenError(f"grasp {k}: the hand is {np.linalg.norm(gap):.3g} m from the object "
                            f"(at most {reach:.3g} m); check the grasp's translation and the object's units")


def partial_folder(out_dir: Path, name: str) -> Path:
    """Where an object's results folder is assembled before it takes its name."""
    return out_dir / f".{name}{PARTIAL_SUFFIX}"


def write_object_results(out_dir: Path, name: str, obj: ObjectMesh, grasps: list[Grasp],
                         hand_for: Callable[[str], HandModel], options: ExportOptions = ExportOptions()) -> Path:
    """Write the whole results folder of one object (see module docstring); returns it."""
    from exporters.mesh import write_mesh
    from exporters.params import write_params
    from exporters.plugins import load_exporter
    from exporters.usd import export_stage

    if not grasps:
        raise CgenError(f"{name}: no grasps to write")
    check_publishable(obj, grasps, hand_for)
    with _publishing(out_dir, name) as partial:
        write_mesh(partial / OBJECT_FILE, obj.vertices, obj.faces)
        source = Path(obj.source).name if obj.source else None   # never a path of this machine
        write_params(partial / GRASPS_FILE, grasps,
                     extra={"object": obj.name, "source": source, "up": obj.up_axis, "provenance": options.provenance})
        export_stage(partial / f"stage.{options.stage_format}", obj, grasps, hand_for, options.export_preset,
                     options.fps, options.approach_frames, options.hold_frames, lift_frames=options.lift_frames,
                     naming=options.joint_names, provenance=options.provenance, sample_stages=options.sample_stages)
        groups = sample_groups(grasps)
        if options.animated_glb:
            from exporters.gltf import export_animated_glb

            for k, group in enumerate(groups):
                if len(group) == 1:       # (an animated glTF holds one hand)
                    grasp = grasps[group[0]]
                    export_animated_glb(partial / f"sample_{k:03d}.glb", obj, grasp, hand_for(grasp.side),
                                        options.export_preset, options.fps, options.approach_frames,
                                        options.hold_frames, lift_frames=options.lift_frames,
                                        naming=options.joint_names, contact=grasps)
        for k, group in enumerate(groups):
            for i in group:
                grasp, hand = grasps[i], hand_for(grasps[i].side)
                uv = None if hand.asset.uv is None else (hand.asset.uv, hand.asset.face_uv)
                stem = f"hand_{k:03d}" if len(group) == 1 else f"hand_{k:03d}_{grasp.side}"
                write_mesh(partial / f"{stem}.{options.mesh_format}", hand.skin_grasp(grasp).vertices[0].numpy(),
                           hand.faces.numpy(), uv=uv)
        if options.previews:
            render.write_png(partial / "preview.png", preview_sheet(obj, grasps, hand_for, options.preview_size))
            contact = contact_image(obj, grasps)
            if contact is not None:
                render.write_png(partial / "contact.png", contact)
        if options.turntable:
            frames = render.turntable(sample_meshes(obj, [grasps[i] for i in groups[0]], hand_for), n_frames=36,
                                      width=options.preview_size[0], height=options.preview_size[1])
            render.write_gif(partial / "turntable.gif", frames, fps=12)
        for exporter in options.exporters:
            load_exporter(exporter)(partial, obj, grasps, hand_for)
    return Path(out_dir) / name


def publish_files(out_dir: Path, name: str, files: dict[str, bytes]) -> Path:
    """A results folder made elsewhere (a cluster worker), ``{relative path: bytes}``, written
    as :func:`write_object_results` writes one: whole or not at all, replacing only a
    results folder. The files must hold a grasp file; paths may not leave the folder."""
    if GRASPS_FILE not in files:
        raise CgenError(f"{name}: the results that came back hold no {GRASPS_FILE}")
    with _publishing(out_dir, name) as partial:
        for relative, data in files.items():
            target = partial / relative
            if Path(relative).is_absolute() or ".." in Path(relative).parts:
                raise CgenError(f"{name}: a returned file would leave the results folder ({relative})")
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(target) as handle:
                handle.write(data)
    return Path(out_dir) / name


@contextmanager
def _publishing(out_dir: Path, name: str) -> Iterator[Path]:
    """The temporary folder to fill; when the body ends, it takes the name ``name`` (an
    earlier results folder moved aside and removed, or put back if the rename fails)."""
    check_output_name(name, name)
    out_dir = ensure_writable_dir(out_dir)
    final = out_dir / name
    check_replaceable(final)
    partial = partial_folder(out_dir, name)
    replaced = out_dir / f".{name}{REPLACED_SUFFIX}"
    for leftover in (partial, replaced):
        _remove_leftover(leftover)
    partial.mkdir()
    try:
        yield partial
        if final.exists():
            final.rename(replaced)
        partial.rename(final)
    except BaseException as exc:
        shutil.rmtree(partial, ignore_errors=True)
        if replaced.exists() and not final.exists():
            replaced.rename(final)
        if isinstance(exc, CgenError):   # name the file the user will look for, not the temporary folder
            raise CgenError(str(exc).replace(str(partial), str(final))) from None
        raise
    shutil.rmtree(replaced, ignore_errors=True)
