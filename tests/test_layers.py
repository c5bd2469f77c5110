"""The package's layers: a lower stage never imports a higher one (docs/architecture.md).

Every import in every module is read from its source, those inside functions too, so a
lazy import cannot hide an upward dependency. Imports under ``if TYPE_CHECKING:`` name a
type for the reader and are not followed: they load nothing."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Bottom to top. A module may import its own subpackage and any lower layer; packages that
# share a layer are independent of each other.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("core",),
    ("exporters",),
    ("hand", "objects"),
    ("contact",),
    ("measure",),
    ("synth",),
    ("learn",),
    ("generation",),
    ("render",),
    ("results",),
    ("evaluation",),
    ("app",),
)
LEVEL = {name: level for level, names in enumerate(LAYERS) for name in names}


def unit_of(module: str) -> str | None:
    """The layer unit a dotted module name belongs to: ``cgen_tool.hand.model`` -> ``hand``."""
    parts = module.split(".")
    if parts[0] == "exporters":
        return "exporters"
    if parts[0] == "cgen_tool" and len(parts) > 1:
        return parts[1] if parts[1] in LEVEL else None
    return None


def imported_modules(path: Path, package: str) -> list[tuple[int, str]]:
    """``(line, absolute module)`` of every import in one source file."""
    tree = ast.parse(path.read_text(), str(path))
    type_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _is_type_checking(block.test)
                 for statement in block.body for n in ast.walk(statement)}
    found = []
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.append((node.lineno, module))
            if module in ("cgen_tool", "cgen_tool.") or module.count(".") == 0:
                found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]   # from cgen_tool import hand
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def source_files() -> list[tuple[Path, str]]:
    files = []
    for top in ("cgen_tool", "exporters"):
        for path in sorted((ROOT / top).rglob("*.py")):
            dotted = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            package = dotted if path.name == "__init__.py" else dotted.rsplit(".", 1)[0]
            files.append((path, package.removesuffix(".__init__")))
    return files


def upward_imports(files: list[tuple[Path, str]]) -> list[str]:
    problems = []
    for path, package in files:
        own = unit_of(package)
        if own is None:
            continue
        for line, module in imported_modules(path, package):
            other = unit_of(module)
            if other is None or other == own:
                continue
            if LEVEL[other] >= LEVEL[own]:
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                problems.append(f"{where}:{line}: {own} imports {other} ({module})")
    return sorted(set(problems))


def test_every_subpackage_has_a_layer() -> None:
    found = {p.name for p in (ROOT / "cgen_tool").iterdir() if (p / "__init__.py").exists()}
    assert found == set(LEVEL) - {"exporters"}


def test_no_module_imports_a_higher_layer() -> None:
    problems = upward_imports(source_files())
    assert not problems, "upward imports:\n" + "\n".join(problems)


def test_an_upward_import_is_caught(tmp_path: Path) -> None:
    """The check itself: a hand module that imports the solver (a higher layer) inside a
    function, relatively, fails it; the same import for type checking only does not."""
    module = tmp_path / "model.py"
    module.write_text("def f():\n    from ..contact.solver import ContactSolver\n    return ContactSolver\n")
    assert upward_imports([(module, "cgen_tool.hand")]) == [
        f"{module}:2: hand imports contact (cgen_tool.contact.solver)"]
    module.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from cgen_tool.contact.solver import X\n")
    assert upward_imports([(module, "cgen_tool.hand")]) == []
