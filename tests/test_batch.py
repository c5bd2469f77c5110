"""Batch export: results per object, manifest, failures, resume after a kill, clean errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from pxr import Usd, UsdSkel

from cli_run import assert_one_line_error, run_cli

from cgen_tool.app.batch import ParamsSource, run_batch
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import Grasp
from cgen_tool.core.hand_layout import mirror_pose
from cgen_tool.hand.model import HandModel
from cgen_tool.core.cancel import CancelToken, Cancelled, cancel_on_signals
from cgen_tool.hand.presets import load_pose
from cgen_tool.results.folder import ExportOptions
from exporters.params import write_params


def make_inputs(root: Path, n: int, corrupt: bool = True) -> tuple[Path, Path]:
    """``n`` small objects in mixed formats, grasp files for each, and optionally a corrupt file."""
    hand = HandModel.builtin("right")
    pose = load_pose("relaxed", hand)[0].numpy().astype(np.float64)
    palm = hand.skin(load_pose("relaxed", hand)).vertices[0].numpy()[hand.part_labels.numpy() == 0]
    inputs, params = root / "in", root / "params"
    inputs.mkdir()
    params.mkdir()
    formats = ["obj", "ply", "stl", "glb"]
    for k in range(n):
        box = trimesh.creation.box([0.05 + 0.005 * k, 0.03, 0.05])
        box.apply_translation([palm[:, 0].mean(), palm[:, 1].min() - 0.015, palm[:, 2].mean()])
        name = f"obj{k:02d}"
        box.export(inputs / f"{name}.{formats[k % len(formats)]}")
        grasps = [Grasp("right", pose, hand.default_shape()[0].numpy(), np.zeros(3), scores={"loss": 0.1 * k}),
                  Grasp("left", mirror_pose(pose), hand.default_shape()[0].numpy(), np.array([0, 0, 0.2]))]
        write_params(params / f"{name}.json", grasps)
    if corrupt:
        (inputs / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01")
    return inputs, params


def test_batch_writes_results_and_records_failures(tmp_path):
    inputs, params = make_inputs(tmp_path, 3)
    out = tmp_path / "out"
    summary = run_batch(inputs, out, ParamsSource(params), ExportOptions(preview_size=(160, 120)), workers=2)
    assert (summary.done, summary.failed, summary.skipped) == (3, 1, 0)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["objects"]["broken"]["status"] == "failed" and "broken.ply" in manifest["objects"]["broken"]["error"]
    record = manifest["objects"]["obj01"]
    assert record["status"] == "done" and record["grasps"] == 2 and record["scores"]["loss"] == pytest.approx(0.1)
    folder = out / "obj01"
    assert {"object.obj", "grasps.json", "stage.usda", "hand_000.obj", "hand_001.obj", "preview.png"} <= set(record["outputs"])
    stage = Usd.Stage.Open(str(folder / "stage.usda"))
    samples = stage.GetPrimAtPath("/Root").GetVariantSet("sample")
    assert samples.GetVariantNames() == ["sample_000", "sample_001"]
    for name in samples.GetVariantNames():   # each sample shows its own hand: one rig of 16 joints and 5 tips
        samples.SetVariantSelection(name)
        skeletons = [UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
        assert len(skeletons) == 1 and len(skeletons[0].GetJointsAttr().Get()) == 21
    lines = (folder / "hand_000.obj").read_text().splitlines()   # the hand's own 1610 vertices, and its UV map
    assert sum(line.startswith("v ") for line in lines) == 1610 and any(line.startswith("vt ") for line in lines)
    assert not any(p.name.endswith(".partial") for p in out.iterdir())
    text = (out / "manifest.json").read_text()      # inputs named relative to the manifest, never absolutely
    assert str(tmp_path) not in text and manifest["objects"]["obj01"]["input"] == "../in/obj01.ply"

    # a second run skips the finished objects and retries the failed one
    mtime = (folder / "stage.usda").stat().st_mtime_ns
    again = run_batch(inputs, out, ParamsSource(params), ExportOptions(previews=False), workers=1)
    assert (again.done, again.failed, again.skipped) == (0, 1, 3)
    assert (folder / "stage.usda").stat().st_mtime_ns == mtime


@dataclass(frozen=True)
class CrashingSource(ParamsSource):
    """Kills its worker process on one object, as an out-of-memory kill would."""

    crash_on: str = "obj01"

    def grasps(self, obj, name, worker):
        if name == self.crash_on:
            os._exit(1)
        return super().grasps(obj, name, worker)


def test_a_dying_worker_costs_only_its_object(tmp_path):
    inputs, params = make_inputs(tmp_path, 5, corrupt=False)
    out = tmp_path / "out"
    summary = run_batch(inputs, out, CrashingSource(params), ExportOptions(previews=False), workers=2)
    assert (summary.done, summary.failed) == (4, 1)
    records = json.loads((out / "manifest.json").read_text())["objects"]
    assert records["obj01"]["status"] == "failed" and "worker process died" in records["obj01"]["error"]
    assert all(records[f"obj{k:02d}"]["status"] == "done" for k in (0, 2, 3, 4))
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "obj00", "obj02", "obj03", "obj04"]


@pytest.mark.parametrize("content, needle", [
    ("[1, 2]", "batch manifest file must hold a JSON object"),
    ('{"format": "cgen-tool.batch"}', "not a cgen-tool batch manifest"),
    ("{not json", "batch manifest file is not valid JSON"),
    (None, "is a folder, not a batch manifest file"),
])
def test_a_bad_manifest_stops_the_batch_and_is_left_alone(tmp_path, content, needle):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = tmp_path / "out"
    out.mkdir()
    if content is None:
        (out / "manifest.json").mkdir()          # unreadable as a file
    else:
        (out / "manifest.json").write_text(content)
    with pytest.raises(CgenError, match=needle):
        run_batch(inputs, out, ParamsSource(params), ExportOptions(previews=False))
    if content is not None:
        assert (out / "manifest.json").read_text() == content
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


def test_name_clash_and_bad_options_fail_before_writing(tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = tmp_path / "out"
    with pytest.raises(CgenError, match="unknown export preset"):
        run_batch(inputs, out, ParamsSource(params), ExportOptions(export_preset="nuke"))
    trimesh.creation.box().export(inputs / "obj00.ply")
    with pytest.raises(CgenError, match="name clash"):
        run_batch(inputs, out, ParamsSource(params))
    assert not out.exists()


def start_console_script(*args: str, **kwargs) -> subprocess.Popen:
    """``cgen-tool ARGS`` as its own process group, so a test can interrupt or kill it."""
    exe = Path(sys.executable).with_name("cgen-tool")
    return subprocess.Popen([str(exe), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kwargs)


def test_killed_batch_resumes_without_redoing(tmp_path):
    inputs, params = make_inputs(tmp_path, 10)
    out = tmp_path / "out"
    args = ("batch", str(inputs), "--out", str(out), "--source", str(params), "--workers", "2", "--no-previews")
    proc = start_console_script(*args)
    manifest = out / "manifest.json"
    deadline = time.time() + 240
    while time.time() < deadline:
        done = json.loads(manifest.read_text())["objects"] if manifest.exists() else {}
        if sum(r["status"] == "done" for r in done.values()) >= 3:
            break
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the hard way: no chance to clean up
    proc.wait()
    first = {k for k, r in json.loads(manifest.read_text())["objects"].items() if r["status"] == "done"}
    assert 3 <= len(first) < 10
    stamps = {name: (out / name / "stage.usda").stat().st_mtime_ns for name in first}

    proc = start_console_script(*args)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 3, err  # the corrupt file fails, so the exit status says so
    final = json.loads(manifest.read_text())["objects"]
    assert sum(r["status"] == "done" for r in final.values()) == 10
    assert final["broken"]["status"] == "failed"
    for name, stamp in stamps.items():
        assert (out / name / "stage.usda").stat().st_mtime_ns == stamp
    assert all(not p.name.endswith(".partial") for p in out.iterdir())


def test_ctrl_c_stops_cleanly_and_the_rerun_finishes(tmp_path):
    inputs, params = make_inputs(tmp_path, 24, corrupt=False)  # enough that the run cannot end before the signal
    out = tmp_path / "out"
    args = ("batch", str(inputs), "--out", str(out), "--source", str(params), "--workers", "1", "--no-previews")
    proc = start_console_script(*args)
    manifest = out / "manifest.json"
    deadline = time.time() + 240
    while time.time() < deadline and not (manifest.exists() and json.loads(manifest.read_text())["objects"]):
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert all(not p.name.endswith(".partial") for p in out.iterdir())
    first = json.loads(manifest.read_text())["objects"]
    assert 1 <= len(first) < 24 and all(r["status"] == "done" for r in first.values())

    proc = start_console_script(*args)
    report, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err
    final = json.loads(manifest.read_text())["objects"]
    assert len(final) == 24 and all(r["status"] == "done" for r in final.values())
    assert f"{24 - len(first)} done, {len(first)} already done, 0 failed" in report


@dataclass(frozen=True)
class SwallowsCtrlC(ParamsSource):
    """A grasp source inside which Ctrl-C lands and is lost, as in a library that catches
    BaseException around a fallback (trimesh's vertex normals do)."""

    at: str = "obj01"

    def grasps(self, obj, name, worker):
        if name == self.at:
            try:
                signal.raise_signal(signal.SIGINT)
            except BaseException:
                pass
        return super().grasps(obj, name, worker)


def test_a_swallowed_ctrl_c_still_stops_the_batch_after_that_object(tmp_path):
    """As the CLI runs it: Ctrl-C cancels the run's token, which the batch checks between objects."""
    inputs, params = make_inputs(tmp_path, 4, corrupt=False)
    before = signal.getsignal(signal.SIGINT)
    with cancel_on_signals(CancelToken(), signal.SIGINT) as token:
        summary = run_batch(inputs, tmp_path / "out", SwallowsCtrlC(params), ExportOptions(previews=False),
                            workers=1, cancel=token)
    assert summary.interrupted and summary.done == 2
    records = json.loads((tmp_path / "out" / "manifest.json").read_text())["objects"]
    assert sorted(records) == ["obj00", "obj01"]
    assert signal.getsignal(signal.SIGINT) is before


def test_cancel_on_signals_cancels_the_token_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    with cancel_on_signals(CancelToken(), signal.SIGTERM) as token:
        token.raise_if_cancelled()  # nothing asked for yet
        try:
            signal.raise_signal(signal.SIGTERM)
        except Cancelled:
            pass
        assert token.cancelled
        with pytest.raises(Cancelled):
            token.raise_if_cancelled()
    assert signal.getsignal(signal.SIGTERM) is before


def test_cancel_from_another_thread_keeps_finished_objects_and_no_half_objects(tmp_path):
    """A GUI's Cancel button: the batch runs in a worker thread, the token is set from the
    main thread once the first object is done; two worker processes were busy then."""
    inputs, params = make_inputs(tmp_path, 8, corrupt=False)
    out = tmp_path / "out"
    token, summaries = CancelToken(), []

    class Bar:
        def update(self, n):
            token.cancel("the user pressed Cancel")

        def set_postfix_str(self, text):
            pass

        def close(self):
            pass

    import threading

    worker = threading.Thread(target=lambda: summaries.append(run_batch(
        inputs, out, ParamsSource(params), ExportOptions(previews=False), workers=2,
        progress=lambda **kw: Bar(), cancel=token)))
    worker.start()
    worker.join(240)
    assert not worker.is_alive()
    summary = summaries[0]
    assert summary.interrupted and 1 <= summary.done < 8
    records = json.loads((out / "manifest.json").read_text())["objects"]
    assert len(records) == summary.done and all(r["status"] == "done" for r in records.values())
    on_disk = sorted(p.name for p in out.iterdir())
    assert on_disk == sorted(["manifest.json", *records])      # no .partial folder, no unrecorded object
    for name in records:
        assert (out / name / "grasps.json").exists() and (out / name / "stage.usda").exists()


def test_timeline_options_reach_the_stage(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                           "--no-previews", "--workers", "1", "--fps", "30", "--approach-frames", "40",
                           "--hold-frames", "5")
    assert code == 0, err
    stage = Usd.Stage.Open(str(out / "obj00" / "stage.usda"))
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 46.0)     # START_FRAME + 40 + 5
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(tmp_path / "o2"), "--source",
                           str(params), "--no-previews", "--workers", "1", "--hold-frames", "-1")
    assert_one_line_error(code, err, "--hold-frames")


def test_batch_stands_every_object_up_by_the_given_axis(tmp_path):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    summary = run_batch(inputs, out, ParamsSource(params), ExportOptions(previews=False), workers=1, up="z")
    assert (summary.done, summary.failed) == (2, 0)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["up"] == "z"
    source = trimesh.load(inputs / "obj00.obj", force="mesh", process=False)
    written = trimesh.load(out / "obj00" / "object.obj", force="mesh", process=False)
    assert np.allclose(np.ptp(written.vertices, 0), np.ptp(source.vertices, 0)[[0, 2, 1]], atol=1e-6)   # z became y
    assert json.loads((out / "obj00" / "grasps.json").read_text())["extra"]["up"] == "z"
