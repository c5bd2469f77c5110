"""``objects``: list or export the object library."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import Context, operator, param


@dataclass(kw_only=True)
class ObjectsParams:
    list: str | None = param(None, "Print the number of objects per family (bare --list: both splits).",
                             choices=("train", "val", "all"), flag_value="all")
    export: Path | None = param(None, "Write objects of --split as OBJ files, with a contact-sheet preview.",
                                dir_only=True)
    split: str = param("val", "Which split --export takes objects from.", choices=("train", "val"))
    count: int = param(8, "How many objects --export writes (spread over the families).", flags=("-n",),
                       minimum=1)


def export_objects(out_dir: Path, split: str, count: int, ctx: Context) -> list[Path]:
    """Write ``count`` objects of ``split`` as OBJ and, when the renderer loads, one PNG sheet of them."""
    from exporters.mesh import write_mesh

    from cgen_tool.core.atomic import ensure_writable_dir
    from cgen_tool.objects.library import build_object, library, spread_over_families

    ensure_writable_dir(out_dir)
    meshes, written = [], []
    for spec in spread_over_families(library(split), count):
        mesh = build_object(spec)
        path = Path(out_dir) / f"{mesh.name}.obj"
        write_mesh(path, mesh.vertices, mesh.faces)
        meshes.append(mesh)
        written.append(path)
        ctx.log(f"wrote {path}")
    try:
        from cgen_tool.render import scene as render
    except ImportError as exc:   # Open3D without its native libraries: meshes are still useful
        ctx.warn(f"no preview: the renderer is unavailable ({exc})")
        return written
    images = []
    for mesh in meshes:
        scene = render.Scene([render.RenderMesh(mesh.vertices, mesh.faces)])
        images.append(scene.render(render.framing_camera(scene), width=320, height=240))
    sheet = Path(out_dir) / f"objects_{split}.png"
    render.write_png(sheet, render.contact_sheet(images, columns=4, labels=[m.name for m in meshes]))
    ctx.log(f"wrote {sheet}")
    return written + [sheet]


@operator("objects", ObjectsParams)
def objects(params: ObjectsParams, ctx: Context) -> dict[str, dict[str, int]]:
    """List or export the object library: training objects and held-out validation objects."""
    from cgen_tool.objects.library import family_counts, library

    listed = params.list if params.list is not None or params.export is not None else "all"
    counts = {}
    if listed is not None:
        for name in (["train", "val"] if listed == "all" else [listed]):
            specs = library(name)
            counts[name] = family_counts(specs)
            ctx.log(f"{name}: {len(specs)} objects")
            for family, n in counts[name].items():
                ctx.log(f"  {family:<14} {n:>5}")
    if params.export is not None:
        export_objects(params.export, params.split, params.count, ctx)
    return counts
