"""cgen-tool: hand-object and hand-hand interactions on demand, with the ContactGen method.

The Python API, a view over the same operators the command line runs::

    >>> import cgen_tool
    >>> result = cgen_tool.generate("mug.obj", samples=20, side="right", seed=0)   # doctest: +SKIP
    >>> result.write("out/mug", preset="blender")                                 # doctest: +SKIP

Importing this package loads nothing heavy and changes nothing in the process; each name
below is imported when first used.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__version__ = "0.1.0"
__all__ = ["generate", "GenerateResult", "evaluate", "load_object", "HandModel", "Grasp", "ObjectMesh",
           "CgenError", "operators", "__version__"]

_WHERE = {
    "generate": "cgen_tool.api", "GenerateResult": "cgen_tool.api", "evaluate": "cgen_tool.api",
    "load_object": "cgen_tool.api", "operators": "cgen_tool.api",
    "HandModel": "cgen_tool.hand.model", "Grasp": "cgen_tool.core.types", "ObjectMesh": "cgen_tool.core.types",
    "CgenError": "cgen_tool.core.errors",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'cgen_tool' has no attribute '{name}'")


def __dir__() -> list[str]:
    return sorted(__all__)
