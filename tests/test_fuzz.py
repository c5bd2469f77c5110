"""Fuzzing the operators (Hypothesis): meshes, pose files, grasp files (and their exports), export presets and
option values, valid, degenerate, extreme and malformed, run in-process through the real
entry point. The contract for every input:

- exit 0 with outputs that pass the output checks (no NaN or infinite value in any mesh,
  stage or JSON file, no temporary or lock file left), or
- exit 1 or 2 with one ``error: ...`` line, or, in a batch, exit 3 with each failure
  recorded as a one-line error;
- never a traceback or an internal error, and never a file written outside the output folder.

``make test`` runs a bounded number of examples (about a minute); ``make fuzz``
(``CGEN_FUZZ_PROFILE=fuzz``) ten times as many.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import shutil
import sys
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from cgen_tool.app.cli import main
from cgen_tool.core.hand_layout import PART_NAMES, POSE_DIM, mirror_pose

PROFILE = os.environ.get("CGEN_FUZZ_PROFILE", "ci")
SCALE = 10 if PROFILE == "fuzz" else 1
LEFTOVER_SUFFIXES = (".tmp", ".partial", ".replaced", ".lock")


def fuzz_settings(examples: int):
    return settings(max_examples=examples * SCALE, deadline=None, database=None, derandomize=PROFILE != "fuzz",
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                           HealthCheck.data_too_large])


# -- running and judging -------------------------------------------------------------------

def cgen(*args: object, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    """``cgen-tool ARGS`` in this process: ``(exit status, stdout, stderr)``."""
    out, err = io.StringIO(), io.StringIO()
    with mock.patch.object(sys, "argv", ["cgen-tool", *map(str, args)]), mock.patch.dict(os.environ, env or {}), \
            redirect_stdout(out), redirect_stderr(err):
        try:
            main()
            code = 0
        except SystemExit as exc:
            code = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")} if folder.exists() else set()


def strict_json(path: Path) -> object:
    def refuse(constant: str) -> None:
        raise AssertionError(f"{path}: {constant} in a JSON output")
    return json.loads(path.read_text(), parse_constant=refuse)


def assert_finite_stage(path: Path) -> None:
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    assert stage is not None, path
    assert math.isfinite(UsdGeom.GetStageMetersPerUnit(stage))
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            times = list(attr.GetTimeSamples())
            picks = [Usd.TimeCode.Default()] if not times else times[::max(1, len(times) // 3)] + times[-1:]
            for time in picks:
                value = attr.Get(time)
                if value is None or isinstance(value, (str, bool)):
                    continue
                try:
                    array = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    continue
                assert np.isfinite(array).all(), f"{path}: {attr.GetPath()} at {time} is not finite"


def assert_good_outputs(out: Path) -> None:
    """Every file a run left in ``out`` is whole and finite."""
    for path in sorted(out.rglob("*")):
        assert not path.name.endswith(LEFTOVER_SUFFIXES), f"left behind: {path}"
        if not path.is_file():
            continue
        suffix = path.suffix.lower()
        if suffix == ".json":
            strict_json(path)
        elif suffix in (".usda", ".usdc"):
            assert_finite_stage(path)
        elif suffix in (".obj", ".ply", ".glb"):
            mesh = trimesh.load(path, force="mesh", process=False)
            assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all(), path
        elif suffix == ".png":
            from PIL import Image

            with Image.open(path) as image:
                image.verify()


def assert_contract(code: int, err: str, out: Path, workdir: Path, before: set[str]) -> None:
    assert "Traceback" not in err and "internal error" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    if code == 0:
        assert not errors, err
    elif code in (1, 2):
        assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0], err
        assert len(errors[0]) > len("error: ") + 5, err
    elif code == 3:
        records = strict_json(out / "manifest.json")["objects"]
        failed = [r for r in records.values() if r["status"] == "failed"]
        assert failed and all(r["error"] and "\n" not in r["error"] and "internal error" not in r["error"]
                              for r in failed), failed
    else:
        raise AssertionError(f"exit status {code}: {err}")
    outside = {p for p in files_under(workdir) - before if not (workdir / p).is_relative_to(out)}
    assert not outside, f"written outside the output folder: {sorted(outside)}"
    if out.exists():
        assert_good_outputs(out)


@pytest.fixture(scope="module")
def grasp_document() -> dict:
    """A valid grasp file: the relaxed right hand and its mirror, at the origin."""
    from cgen_tool.hand.model import HandModel
    from cgen_tool.hand.presets import load_pose

    hand = HandModel.builtin("right")
    pose = load_pose("relaxed", hand)[0].numpy().astype(np.float64)
    shape = hand.default_shape()[0].numpy().astype(np.float64).tolist()
    return {"format": "cgen-tool.grasps", "version": 1, "layout": "mano", "grasps": [
        {"side": "right", "hand": "builtin", "pose": pose.tolist(), "shape": shape, "trans": [0.0, 0.0, 0.0],
         "scores": {"loss": 0.1}},
        {"side": "left", "hand": "builtin", "pose": mirror_pose(pose).tolist(), "shape": shape,
         "trans": [0.0, 0.0, 0.1], "scores": {}}]}


class Workspace:
    """A fresh folder per example: inputs in ``in/`` and ``params/``, outputs in ``out/``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(tempfile.mkdtemp(dir=root))
        self.inputs, self.params, self.out = self.root / "in", self.root / "params", self.root / "out"
        self.inputs.mkdir()
        self.params.mkdir()

    def __enter__(self) -> "Workspace":
        return self

    def __exit__(self, *exc: object) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def box(self, name: str = "box") -> Path:
        path = self.inputs / f"{name}.obj"
        trimesh.creation.box([0.08, 0.05, 0.06]).export(path)
        return path

    def run(self, *args: object, env: dict[str, str] | None = None) -> tuple[int, str, str]:
        before = files_under(self.root)
        code, stdout, err = cgen(*args, env=env)
        event(f"{args[0]}: exit {code}")       # the statistics show what share of the inputs ran through
        assert_contract(code, err, self.out, self.root, before)
        return code, stdout, err


# -- strategies ----------------------------------------------------------------------------

EXTREMES = [0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 1e300, 5e-324, 0.05, -0.05, 0.1, 1.0, 3.0]
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(EXTREMES),
                    st.integers(-10**40, 10**40))
coordinates = st.one_of(st.floats(-0.2, 0.2), st.sampled_from(EXTREMES), st.floats(allow_nan=True, allow_infinity=True))
json_values = st.recursive(st.none() | st.booleans() | numbers | st.text(max_size=6),
                           lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner,
                                                                                        max_size=4),
                           max_leaves=12)


def _format_number(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


@st.composite
def mesh_files(draw) -> tuple[str, bytes]:
    """An object file: a box of some size and place, random vertices and faces (NaN, huge,
    out-of-range indices included), or malformed text; as OBJ, OFF, ASCII PLY or ASCII STL."""
    kind = draw(st.sampled_from(["box", "box", "random", "junk"]))
    if kind == "box":
        size = draw(st.one_of(st.floats(0.01, 0.3), st.sampled_from([1e-4, 0.002, 0.6, 5.0, 60.0, 2000.0])))
        mesh = trimesh.creation.box([size, size * draw(st.sampled_from([1.0, 0.5, 0.5, 1e-9])), size])
        mesh.apply_translation([draw(st.sampled_from([0.0, 0.0, 0.03, 2.0, 1e6])), 0.0, 0.0])
        vertices, faces = mesh.vertices.tolist(), mesh.faces.tolist()
    elif kind == "random":
        vertices = draw(st.lists(st.tuples(coordinates, coordinates, coordinates), max_size=10))
        index = st.integers(-2, len(vertices) + 1)
        faces = draw(st.lists(st.tuples(index, index, index), max_size=12))
    else:
        text = draw(st.text(alphabet="vf0123456789.-e /\n#nai", max_size=200))
        return draw(st.sampled_from(["obj", "off", "ply", "stl"])), text.encode()
    fmt = draw(st.sampled_from(["obj", "obj", "off", "ply", "stl"]))
    v = [" ".join(_format_number(c) for c in vertex) for vertex in vertices]
    if fmt == "obj":
        text = "".join(f"v {line}\n" for line in v) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
    elif fmt == "off":
        text = f"OFF\n{len(v)} {len(faces)} 0\n" + "".join(f"{line}\n" for line in v) + \
            "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
    elif fmt == "ply":
        text = ("ply\nformat ascii 1.0\n" f"element vertex {len(v)}\nproperty float x\nproperty float y\n"
                f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
                + "".join(f"{line}\n" for line in v) + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))
    else:
        facets = []
        for a, b, c in faces:
            corners = [v[i] if 0 <= i < len(v) else "0 0 0" for i in (a, b, c)]
            facets.append("facet normal 0 0 0\nouter loop\n" + "".join(f"vertex {p}\n" for p in corners)
                          + "endloop\nendfacet\n")
        text = "solid fuzz\n" + "".join(facets) + "endsolid fuzz\n"
    return fmt, text.encode()


def number_lists(low: int, high: int):
    return st.lists(numbers, min_size=low, max_size=high)


def nearly_valid(size: int, scale: float):
    """``size`` plausible numbers (within ±scale), one of them sometimes replaced by an extreme."""
    @st.composite
    def draw_list(draw) -> list:
        values = draw(st.lists(st.floats(-scale, scale), min_size=size, max_size=size))
        if draw(st.booleans()):
            values[draw(st.integers(0, size - 1))] = draw(numbers)
        return values
    return draw_list()


pose_documents = st.one_of(
    st.fixed_dictionaries({"pose": nearly_valid(POSE_DIM, 2.0)}),
    st.fixed_dictionaries({"pose": number_lists(POSE_DIM - 2, POSE_DIM + 1)}),
    st.fixed_dictionaries({}, optional={
        "joints": st.dictionaries(st.sampled_from(list(PART_NAMES[1:])), nearly_valid(3, 90.0), max_size=5),
        "global_rotation_deg": nearly_valid(3, 180.0)}),
    st.fixed_dictionaries({}, optional={
        "joints": st.dictionaries(st.sampled_from(list(PART_NAMES[1:]) + ["elbow"]), number_lists(2, 4), max_size=5),
        "global_rotation_deg": number_lists(2, 4)}),
    json_values)


@st.composite
def grasp_documents(draw, base: dict) -> dict | object:
    """The valid grasp file with some of its fields replaced by fuzz."""
    if draw(st.integers(0, 9)) == 0:
        return draw(json_values)
    document = json.loads(json.dumps(base))
    for key in draw(st.lists(st.sampled_from(["format", "version", "layout", "grasps"]), max_size=1)):
        document[key] = draw(json_values)
    if isinstance(document.get("grasps"), list) and document["grasps"] and isinstance(document["grasps"][0], dict):
        record = document["grasps"][0]
        fields = {"side": st.sampled_from(["right", "left", "both", "", 1, None]),
                  "hand": st.sampled_from(["builtin", "mano", 3, None]),
                  "pose": st.one_of(nearly_valid(POSE_DIM, 1.5), number_lists(POSE_DIM - 1, POSE_DIM + 1)),
                  "shape": st.one_of(nearly_valid(6, 1.0), number_lists(0, 8)),
                  "trans": st.one_of(nearly_valid(3, 0.05), number_lists(2, 4), st.lists(st.sampled_from([0.0, 0.3, 2.0, 80.0]), min_size=3,
                                                                   max_size=3)),
                  "scores": st.dictionaries(st.text(max_size=4), json_values, max_size=3)}
        for name in draw(st.lists(st.sampled_from(sorted(fields)), max_size=3, unique=True)):
            record[name] = draw(fields[name])
        if record and draw(st.booleans()):
            record.pop(draw(st.sampled_from(sorted(record))))
    return document


@st.composite
def maps_texts(draw) -> str:
    """A grasp's ``maps`` field: junk text, a valid archive, or one with an array of a wrong
    shape or type, NaN, an out-of-range part, or one missing."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.text(max_size=12))
    n = draw(st.integers(0, 6))
    arrays = {"points": np.zeros((n, 3)), "normals": np.zeros((n, 3)), "contact": np.zeros(n),
              "part": np.zeros(n, np.int64), "direction": np.zeros((n, 3))}
    if kind >= 2:
        arrays[draw(st.sampled_from(sorted(arrays)))] = draw(st.sampled_from(
            [np.full(n, np.nan), np.zeros((n, 2)), np.array(["a"] * n), np.full(n, 99, np.int64), np.zeros(0)]))
    if kind == 3:
        arrays.pop(draw(st.sampled_from(sorted(arrays))))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def option_values(valid: list[str]):
    """A valid value three times in four, else an integer, a special number or a word."""
    fuzz = st.one_of(st.integers(-2**70, 2**70).map(str), st.sampled_from(["nan", "inf", "-inf", "1e308", "0", "-1",
                                                                            "0.5", ""]),
                     st.text(alphabet="abcxyz-_/.", max_size=6))
    return st.one_of(st.sampled_from(valid), st.sampled_from(valid), st.sampled_from(valid), fuzz)


def _dumps(document: object) -> str:
    return json.dumps(document)    # NaN and Infinity as Python writes them: what a careless script writes


# -- the fuzz tests ------------------------------------------------------------------------

@fuzz_settings(40)
@given(data=mesh_files(), units=st.sampled_from([None, "m", "cm", "mm", "in"]),
       previews=st.sampled_from([False, False, False, True]))
def test_fuzzed_meshes(tmp_path, grasp_document, data, units, previews):
    fmt, content = data
    with Workspace(tmp_path) as ws:
        (ws.inputs / f"thing.{fmt}").write_bytes(content)
        (ws.params / "thing.json").write_text(_dumps(grasp_document))
        args = ["batch", ws.inputs, "--out", ws.out, "--source", ws.params, "--workers", "1",
                "--previews" if previews else "--no-previews"]
        code, _, err = ws.run(*args, *(["--units", units] if units else []))
        if code == 0:
            record = strict_json(ws.out / "manifest.json")["objects"]["thing"]
            assert record["status"] == "done" and record["grasps"] == 2


@fuzz_settings(40)
@given(document=pose_documents, side=st.sampled_from(["right", "left"]))
def test_fuzzed_pose_files(tmp_path, document, side):
    with Workspace(tmp_path) as ws:
        pose = ws.inputs / "pose.json"
        pose.write_text(_dumps(document))
        code, _, err = ws.run("hand", "--pose", pose, "--side", side, "--format", "obj", "--no-preview",
                              "--out", ws.out)
        if code == 0:
            assert (ws.out / "hand_{}_pose.obj".format(side)).is_file()


@fuzz_settings(30)
@given(data=st.data())
def test_fuzzed_grasp_files(tmp_path, grasp_document, data):
    document = data.draw(grasp_documents(grasp_document))
    with Workspace(tmp_path) as ws:
        ws.box()
        (ws.params / "box.json").write_text(_dumps(document))
        code, _, _ = ws.run("batch", ws.inputs, "--out", ws.out, "--source", ws.params, "--workers", "1",
                            "--no-previews")
        if code == 0:
            ws.run("eval", ws.out, "--no-simulate")
            assert strict_json(ws.out / "eval.json")["box"]["contact"] >= 0.0


@fuzz_settings(20)
@given(data=st.data(), samples=option_values(["0", "1", "0,1", "1-1", "0-1"]), maps=st.one_of(st.none(), maps_texts()))
def test_fuzzed_exports_of_grasp_files(tmp_path, grasp_document, data, samples, maps):
    document = data.draw(grasp_documents(grasp_document))
    if maps is not None and isinstance(document, dict) and isinstance(document.get("grasps"), list) \
            and document["grasps"] and isinstance(document["grasps"][0], dict):
        document["grasps"][0]["maps"] = maps
    with Workspace(tmp_path) as ws:
        box = ws.box()
        (ws.params / "box.json").write_text(_dumps(document))
        code, _, _ = ws.run("export", ws.params / "box.json", "--object", box, "--samples", samples, "--out", ws.out,
                            "--no-previews")
        if code == 0:
            written = strict_json(ws.out / "box" / "grasps.json")["grasps"]
            assert 1 <= len(written) <= 2 and (ws.out / "box" / "stage.usda").is_file()


@pytest.fixture(scope="module")
def preset_root(tmp_path_factory) -> Path:
    """A copy of the project's presets (and a link to its model) that a test may add presets to."""
    from cgen_tool.core.paths import model_dir, presets_dir

    root = tmp_path_factory.mktemp("root")
    shutil.copytree(presets_dir(), root / "presets")
    (root / "model").symlink_to(model_dir())
    return root


@fuzz_settings(20)
@given(preset=st.fixed_dictionaries({
    "upAxis": st.sampled_from(["Y", "Z", "Y", "Z", "y", "X", "", 1, None]),
    "metersPerUnit": st.one_of(st.sampled_from([1.0, 0.01]), st.floats(1e-5, 10.0), numbers)}, optional={
    "fps": st.one_of(st.sampled_from([24, 30.0]), st.floats(1.0, 120.0), numbers),
    "approach_frames": st.one_of(st.integers(1, 30), st.integers(-5, 50), st.sampled_from([10**9, 10**30]), numbers),
    "hold_frames": st.one_of(st.integers(0, 30), st.integers(-5, 50), numbers)}))
def test_fuzzed_export_presets(tmp_path, grasp_document, preset_root, preset):
    (preset_root / "presets" / "export" / "fuzz.json").write_text(_dumps(preset))
    with Workspace(tmp_path) as ws:
        ws.box()
        (ws.params / "box.json").write_text(_dumps(grasp_document))
        ws.run("batch", ws.inputs, "--out", ws.out, "--source", ws.params, "--workers", "1", "--no-previews",
               "--export-preset", "fuzz", env={"CGEN_TOOL_ROOT": str(preset_root)})


@fuzz_settings(30)
@given(options=st.fixed_dictionaries({}, optional={
    "--export-preset": option_values(["blender", "maya", "houdini", "omniverse"]),
    "--stage-format": option_values(["usda", "usdc"]),
    "--mesh-format": option_values(["obj", "ply", "glb"]),
    "--units": option_values(["m", "cm", "mm", "in"]),
    "--samples": option_values(["1", "20"]),
    "--seed": option_values(["0", "4294967295"]),
    "--candidates": option_values(["1", "3"]),
    "--side": option_values(["right", "left", "both"]),
    "--exporter": option_values(["scene-glb"]),
    "--workers": st.sampled_from(["1", "0", "-1", "65", "x", "1.5"])}))
def test_fuzzed_batch_options(tmp_path, grasp_document, options):
    options.setdefault("--workers", "1")       # a pool of spawned workers costs seconds, and is tested elsewhere
    with Workspace(tmp_path) as ws:
        ws.box()
        (ws.params / "box.json").write_text(_dumps(grasp_document))
        args = [item for pair in options.items() for item in pair]
        ws.run("batch", ws.inputs, "--out", ws.out, "--source", ws.params, "--no-previews", *args)


@fuzz_settings(6)
@given(options=st.fixed_dictionaries({}, optional={
    "--samples": option_values(["1", "2"]),
    "--seed": option_values(["0", "7", "4294967295"]),
    "--candidates": option_values(["1", "1.5"]),
    "--side": option_values(["right", "left", "both"]),
    "--lock": option_values(["contact", "contact+part"]),
    "--preset": option_values(["fast"])}))
def test_fuzzed_generate_options(tmp_path, options):
    """Generation options; valid draws are kept small (a few samples, the fast solver)."""
    options.setdefault("--preset", "fast")
    options.setdefault("--samples", "1")
    options.setdefault("--candidates", "1")
    for name, small in (("--samples", 2.0), ("--candidates", 1.5)):   # a valid but large value only costs time
        try:
            value = float(options[name])
        except ValueError:
            continue
        if small < value <= (1000 if name == "--samples" else 20):
            options[name] = str(int(small)) if name == "--samples" else str(small)
    with Workspace(tmp_path) as ws:
        obj = ws.box()
        args = [item for pair in options.items() for item in pair]
        code, _, _ = ws.run("generate", obj, "--out", ws.out, "--no-previews", *args)
        if code == 0:
            grasps = strict_json(ws.out / "box" / "grasps.json")["grasps"]
            assert len(grasps) == int(options["--samples"])
