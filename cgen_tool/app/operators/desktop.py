"""``app``: the desktop authoring app (an Open3D window over the same operators)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import Context, operator, param


@dataclass(kw_only=True)
class AppParams:
    object: Path | None = param(None, "An object to open at start.", argument=True)


@operator("app", AppParams)
def app(params: AppParams, ctx: Context) -> None:
    """Open the desktop app: open an asset, generate grasps, pick, nudge and re-solve them,
    and export the ones you keep, in a 3D viewport (needs a display; headless machines use
    generate and batch)."""
    from cgen_tool.app.desktop.display import HEADLESS_HINT, display_problem
    from cgen_tool.core.errors import CgenError

    problem = display_problem()
    if problem is not None:
        raise CgenError(f"the app cannot open a window: {problem}; {HEADLESS_HINT}")
    from cgen_tool.app.desktop.model import AppModel
    from cgen_tool.app.desktop.window import run

    model = AppModel()
    try:
        run(model, str(params.object) if params.object else None)
    finally:
        model.close()
