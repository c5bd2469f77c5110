"""The Python API (the README's example, run as written) and plugins installed as packages."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pybullet_data
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = Path(sys.executable).with_name("cgen-tool")
MUG = Path(pybullet_data.getDataPath()) / "objects" / "mug.obj"


def readme_example() -> str:
    """The Python block of the README's "Python API" section."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    return section[section.index("```python") + len("```python"):section.index("```", section.index("```python") + 9)]


def test_importing_the_package_changes_nothing_and_loads_nothing_heavy():
    probe = ("import os, sys; before = dict(os.environ); import cgen_tool; "
             "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'numpy', 'open3d', 'pybullet')); "
             "print(os.environ == before, heavy, sorted(cgen_tool.__all__) == sorted(dir(cgen_tool)))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True [] True"


def test_the_readme_example_runs(tmp_path, monkeypatch):
    from exporters.mesh import write_mesh

    from cgen_tool.objects.library import build_object, library_entry

    mug = build_object(library_entry("pybullet/mug"))       # the bundled mug, closed
    write_mesh(tmp_path / "mug.obj", mug.vertices, mug.faces)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(readme_example(), "README.md", "exec"), namespace)
    result, folder = namespace["result"], namespace["folder"]
    assert len(result.grasps) == 4 and {g.side for g in result.grasps} == {"right"}
    assert folder == Path("out/mug") and (folder / "stage.usda").exists()
    written = json.loads((folder / "grasps.json").read_text())["grasps"]
    assert np.allclose([w["pose"] for w in written], [g.pose for g in result.grasps], atol=1e-6)
    overall = namespace["metrics"]["overall"]
    assert overall["contact_2mm"] >= 0.5 and 0.0 <= overall["penetration_volume"] < 5.0


@pytest.mark.parametrize("values, needle", [
    ({"samples": 0}, "--samples: 0 must be between 1 and 1000"),
    ({"side": "up"}, "--side: 'up' is not one of right, left, either, two, both"),
    ({"preset": "slow"}, "--preset: 'slow' is not one of balanced, best, fast"),
    ({"candidates": float("nan")}, "--candidates: nan must be between 1.0 and 20.0"),
])
def test_the_api_checks_parameters_before_any_work(values, needle, tmp_path):
    import cgen_tool

    with pytest.raises(cgen_tool.CgenError) as caught:
        cgen_tool.generate(tmp_path / "no such file.obj", **values)
    assert str(caught.value) == needle


PLUGIN = '''
"""A studio's plugin: one exporter, one operator."""
from dataclasses import dataclass
from pathlib import Path

from cgen_tool.app.registry import operator, param


def export(folder, obj, grasps, hand_for):
    path = Path(folder) / "grasp_count.txt"
    path.write_text(f"{obj.name}: {len(grasps)} grasps, sides {sorted({g.side for g in grasps})}\\n")
    return [path]


@dataclass
class HelloParams:
    name: str = param("world", "Whom to greet.")


@operator("hello", HelloParams)
def hello(params, ctx):
    """Greet someone (a plugin operator)."""
    ctx.log(f"hello, {params.name}")
'''


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory) -> Path:
    """A tiny plugin package, really installed (pip, into its own folder)."""
    source = tmp_path_factory.mktemp("plugin_source")
    (source / "studio_extras.py").write_text(PLUGIN)
    (source / "pyproject.toml").write_text(textwrap.dedent('''
        [build-system]
        requires = ["setuptools>=68"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "studio-extras"
        version = "0.1"
        [tool.setuptools]
        py-modules = ["studio_extras"]
        [project.entry-points."cgen_tool.exporters"]
        grasp-count = "studio_extras:export"
        [project.entry-points."cgen_tool.operators"]
        hello = "studio_extras:hello"
        '''))
    site = tmp_path_factory.mktemp("plugin_site")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(site), str(source)], check=True, capture_output=True)
    return site


def run_with(site: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run([str(CLI), *args], capture_output=True, text=True, env=env, timeout=300)


def test_an_installed_exporter_is_used_by_name(plugin_site, tmp_path):
    shutil.copy(MUG, tmp_path / "mug.obj")
    done = run_with(plugin_site, "generate", str(tmp_path / "mug.obj"), "-n", "2", "--candidates", "1",
                    "--no-previews", "--exporter", "grasp-count", "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "out" / "mug" / "grasp_count.txt").read_text() == "mug: 2 grasps, sides ['right']\n"
    unknown = run_with(plugin_site, "generate", str(tmp_path / "mug.obj"), "--exporter", "nope",
                       "--out", str(tmp_path / "out2"))
    assert unknown.returncode == 1 and "unknown exporter 'nope'" in unknown.stderr
    assert "grasp-count" in unknown.stderr and not (tmp_path / "out2" / "mug").exists()


def test_an_installed_operator_becomes_a_command(plugin_site):
    listed = run_with(plugin_site, "--help")
    assert "hello" in listed.stdout and "Greet someone" in listed.stdout
    done = run_with(plugin_site, "hello", "--name", "studio")
    assert done.returncode == 0 and done.stdout.strip() == "hello, studio"
    assert "hello" not in subprocess.run([str(CLI), "--help"], capture_output=True, text=True).stdout
