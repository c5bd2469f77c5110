"""Regressions of the hostile-user trial (issue 24): each case is a one-line error or a
correct result, and never a lost, replaced or half-written file.

The cases run through the real entry point (``run_cli``) or, for concurrency and faults,
through real processes: a second ``cgen-tool`` run, a killed lock holder, a full tmpfs.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from cli_run import assert_one_line_error, run_cli
from synthetic_mano import synthetic_right, write_mano
from test_batch import make_inputs

from cgen_tool.core.errors import CgenError
from cgen_tool.core.lock import lock_path, output_lock
from cgen_tool.results.folder import is_results_folder

EXPORT_ONLY = ("--no-previews", "--workers", "1")


def cgen(*args: str, **kwargs) -> subprocess.Popen:
    """``cgen-tool ARGS`` in a process of its own."""
    return subprocess.Popen([sys.executable, "-m", "cgen_tool.app.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def hold_lock(output: Path, inside: bool) -> subprocess.Popen:
    """A process that takes the lock of ``output`` and keeps it until killed."""
    code = ("import sys, time; from pathlib import Path; from cgen_tool.core.lock import output_lock\n"
            f"with output_lock(Path({str(output)!r}), inside={inside}, command='cgen-tool batch (test holder)'):\n"
            "    print('locked', flush=True); time.sleep(600)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def one_box(folder: Path, name: str = "box", size: float = 0.06) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.obj"
    trimesh.creation.box([size, size * 0.6, size]).export(path)
    return path


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- lost results under concurrency ------------------------------------------------------

def test_a_second_run_on_a_locked_output_fails_at_once_naming_the_holder(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    holder = hold_lock(out, inside=True)
    try:
        code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                               *EXPORT_ONLY)
        assert_one_line_error(code, err, f"in use by PID {holder.pid}", "cgen-tool batch (test holder)", "--wait")
        assert not (out / "obj00").exists() and not (out / "manifest.json").exists()
        # generate locks the object folder it writes, beside it
        obj = one_box(tmp_path / "objects")
        object_holder = hold_lock(out / "box", inside=False)
        try:
            code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--out", str(out), "-n", "1")
            assert_one_line_error(code, err, f"in use by PID {object_holder.pid}")
        finally:
            object_holder.kill()
            object_holder.wait()
    finally:
        holder.kill()      # SIGKILL: no clean-up runs; the kernel drops the flock
        holder.wait()
    # the killed holder's lock file is still there, and free: the next run takes it over
    assert lock_path(out, inside=True).exists()
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                           *EXPORT_ONLY)
    assert code == 0, err
    assert is_results_folder(out / "obj00") and is_results_folder(out / "obj01")
    assert not lock_path(out, inside=True).exists()     # released, and removed, on the way out


def test_the_lock_is_released_on_an_error_and_refuses_links_and_devices(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(CgenError, match="boom"):
        with output_lock(out, inside=True):
            raise CgenError("boom")
    with output_lock(out, inside=True):     # free again at once
        pass
    (out / ".lock").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(CgenError, match="is a symbolic link"):
        with output_lock(out, inside=True):
            pass
    assert not (tmp_path / "elsewhere").exists()
    (out / ".lock").unlink()
    os.mkfifo(out / ".lock")
    with pytest.raises(CgenError, match="not a regular file"):
        with output_lock(out, inside=True):
            pass


def test_two_concurrent_batches_on_one_out_complete_every_object_exactly_once(tmp_path):
    inputs, params = make_inputs(tmp_path, 6, corrupt=False)
    out = tmp_path / "out"
    args = ("batch", str(inputs), "--out", str(out), "--source", str(params), "--workers", "1", "--previews", "--wait")
    first, second = cgen(*args), cgen(*args)
    results = [p.communicate(timeout=300) for p in (first, second)]
    assert (first.returncode, second.returncode) == (0, 0), results
    # whichever took the folder first did all six objects; the other then found them done
    logs = sorted(stdout for stdout, _ in results)
    assert "0 done, 6 already done, 0 failed" in logs[0] and "6 done, 0 already done, 0 failed" in logs[1], logs
    records = json.loads((out / "manifest.json").read_text())["objects"]
    assert sorted(records) == [f"obj{k:02d}" for k in range(6)]
    for name, record in records.items():
        assert record["status"] == "done" and record["grasps"] == 2
        assert {"grasps.json", "object.obj", "stage.usda"} <= set(record["outputs"])
        assert is_results_folder(out / name)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"] + [f"obj{k:02d}" for k in range(6)]


def test_with_wait_a_second_run_waits_for_the_holder_then_resumes(tmp_path):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    holder = hold_lock(out, inside=True)
    log = tmp_path / "stderr.txt"
    with log.open("w") as stderr:
        waiting = subprocess.Popen([sys.executable, "-m", "cgen_tool.app.cli", "batch", str(inputs), "--out", str(out),
                                    "--source", str(params), *EXPORT_ONLY, "--wait"], stdout=subprocess.PIPE,
                                   stderr=stderr, text=True)
        deadline = time.monotonic() + 120
        while f"waiting for PID {holder.pid}" not in log.read_text() and time.monotonic() < deadline:
            assert waiting.poll() is None, log.read_text()
            time.sleep(0.1)
        time.sleep(0.5)
        assert waiting.poll() is None and not (out / "manifest.json").exists()   # still waiting, nothing written
        holder.kill()
        holder.wait()
        stdout, _ = waiting.communicate(timeout=120)
    assert waiting.returncode == 0, log.read_text()
    assert "2 done, 0 already done, 0 failed" in stdout
    assert is_results_folder(out / "obj00") and is_results_folder(out / "obj01")


def test_a_folder_no_manifest_line_vouches_for_is_made_again(tmp_path, monkeypatch, capsys):
    """A run killed after a worker renamed its folder but before the manifest said so."""
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    assert run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                   *EXPORT_ONLY)[0] == 0
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["objects"]["obj01"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    code, stdout, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                                *EXPORT_ONLY)
    assert code == 0, err
    assert "1 done, 1 already done" in stdout
    record = json.loads((out / "manifest.json").read_text())["objects"]["obj01"]
    assert record["status"] == "done" and record["grasps"] == 2


# -- destructive writes ------------------------------------------------------------------

def test_eval_json_onto_a_device_or_a_folder_is_refused(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = tmp_path / "out"
    assert run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                   *EXPORT_ONLY)[0] == 0
    fifo = tmp_path / "full"        # a special file, as /dev/full is (without touching the real one)
    os.mkfifo(fifo)
    code, _, err = run_cli(monkeypatch, capsys, "eval", str(out), "--no-simulate", "--json", str(fifo))
    assert_one_line_error(code, err, str(fifo), "is a device or special file")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    code, _, err = run_cli(monkeypatch, capsys, "eval", str(out), "--no-simulate", "--json", str(tmp_path))
    assert_one_line_error(code, err, "is a folder, not a file to write")


@pytest.mark.parametrize("kind", ["file", "foreign folder", "fifo", "link"])
def test_an_output_path_holding_something_else_is_left_alone(monkeypatch, capsys, tmp_path, kind):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    out.mkdir()
    target = out / "obj00"
    if kind == "file":
        target.write_text("the user's notes\n")
    elif kind == "foreign folder":
        target.mkdir()
        (target / "notes.txt").write_text("the user's notes\n")
    elif kind == "fifo":
        os.mkfifo(target)          # the object named `null` beside a `null` device
    else:
        target.symlink_to(tmp_path / "params")
    before = {p.name: os.lstat(p).st_mode for p in out.iterdir()}
    for _ in range(2):             # and the run after that one gives the same line, not a traceback
        code, stdout, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source",
                                    str(params), *EXPORT_ONLY)
        assert code == 3, err
        record = json.loads((out / "manifest.json").read_text())["objects"]["obj00"]
        assert record["status"] == "failed" and "left as it is" in record["error"]
        assert is_results_folder(out / "obj01")
    assert {p.name: os.lstat(p).st_mode for p in out.iterdir() if p.name in before} == before
    assert not any(p.name.endswith((".replaced", ".partial")) for p in out.iterdir())
    if kind == "file":
        assert target.read_text() == "the user's notes\n"
    if kind == "foreign folder":
        assert [p.name for p in target.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("filename", ["..obj", "...obj", ".hidden.obj"])
def test_object_files_that_cannot_name_a_folder(monkeypatch, capsys, tmp_path, filename):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    shutil.copy(inputs / "obj00.obj", inputs / filename)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("kept\n")
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(inputs / filename), "--out", str(out))
    assert_one_line_error(code, err, "cannot name a results folder")
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                           *EXPORT_ONLY)
    assert code == 3, err
    records = json.loads((out / "manifest.json").read_text())["objects"]
    assert records["obj00"]["status"] == "done"
    assert records[Path(filename).stem]["status"] == "failed"
    assert (out / "keep.txt").read_text() == "kept\n"


# -- silent bad output -------------------------------------------------------------------

def _grasp_file(params: Path, name: str, **change) -> None:
    document = json.loads((params / f"{name}.json").read_text())
    document["grasps"][0].update(change)
    (params / f"{name}.json").write_text(json.dumps(document))


@pytest.mark.parametrize("change, needle", [
    ({"pose": [1e20] * 3 + [0.0] * 45}, "pose: 1e+20 is out of range"),
    ({"trans": [1e30, 0.0, 0.0]}, "trans: 1e+30 is out of range"),
    ({"trans": [50.0, 0.0, 0.0]}, "m from the object (at most 1 m)"),
    ({"pose": [float("nan")] + [0.0] * 47}, "pose contains NaN"),
])
def test_grasp_files_that_would_export_nonsense_are_recorded_failures(monkeypatch, capsys, tmp_path, change, needle):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    _grasp_file(params, "obj00", **change)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                           *EXPORT_ONLY)
    assert code == 3, err
    records = json.loads((out / "manifest.json").read_text())["objects"]
    assert records["obj00"]["status"] == "failed" and needle in records["obj00"]["error"], records["obj00"]
    assert not (out / "obj00").exists() and records["obj01"]["status"] == "done"


def test_a_huge_rotation_in_a_pose_file_is_one_line(monkeypatch, capsys, tmp_path):
    pose = tmp_path / "spin.json"
    pose.write_text(json.dumps({"global_rotation_deg": [1e20, 0, 0]}))
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", str(pose), "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, "spin.json: global_rotation_deg", "out of range")
    assert not (tmp_path / "out").exists()


def test_a_mano_pickle_without_faces_is_refused(monkeypatch, capsys, tmp_path):
    data = synthetic_right()
    data["f"] = np.zeros((0, 3), np.uint32)
    write_mano(tmp_path / "MANO_RIGHT.pkl", data)
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--hand", "mano", "--mano-dir", str(tmp_path),
                           "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, "MANO_RIGHT.pkl: f holds 0 faces")
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--hand", "mano", "--mano-dir", str(tmp_path / "MANO_RIGHT.pkl"))
    assert_one_line_error(code, err, "is a file; --mano-dir takes the folder")


# -- tracebacks instead of one line ------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (("--seed", "-1"), "Invalid value for '--seed'"),
    (("--seed", str(2**70)), "Invalid value for '--seed'"),
    (("--candidates", "inf"), "Invalid value for '--candidates'"),
    (("--samples", "many"), "Invalid value for '-n' / '--samples'"),
    (("--no-such-option",), "No such option '--no-such-option'"),
])
def test_bad_options_are_one_usage_line(monkeypatch, capsys, tmp_path, args, needle):
    obj = one_box(tmp_path)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--out", str(tmp_path / "out"), *args)
    assert code == 2
    assert_one_line_error(code, err, needle, "see 'cgen-tool generate --help'")


def test_a_missing_argument_is_one_usage_line(monkeypatch, capsys):
    code, _, err = run_cli(monkeypatch, capsys, "generate")
    assert code == 2
    assert_one_line_error(code, err, "Missing argument 'OBJECT'")


@pytest.mark.parametrize("text, needle", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"pose": [' + "9" * 400 + "]}", "must be a list of numbers"),
    ('{"pose": [' + "9" * 5000 + "]}", "unreadable number"),
])
def test_pose_files_that_break_parsers_are_one_line(monkeypatch, capsys, tmp_path, text, needle):
    pose = tmp_path / "pose.json"
    pose.write_text(text)
    code, _, err = run_cli(monkeypatch, capsys, "hand", "--pose", str(pose), "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, "pose.json", needle)


def test_a_usd_stage_of_absurd_units_is_one_line(monkeypatch, capsys, tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "huge.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1e30)
    mesh = UsdGeom.Mesh.Define(stage, "/box")
    box = trimesh.creation.box([0.06, 0.04, 0.06])
    mesh.GetPointsAttr().Set([tuple(v) for v in box.vertices.tolist()])
    mesh.GetFaceVertexCountsAttr().Set([3] * len(box.faces))
    mesh.GetFaceVertexIndicesAttr().Set(box.faces.reshape(-1).tolist())
    stage.Save()
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(path), "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, "huge.usda", "the stage's metersPerUnit", "check the units")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("size_file_units, units, needle", [
    (1000.0, "m", "1e+03 m across read in m"),       # a 1 km object
    (0.5, "mm", "0.0005 m across read in mm"),       # a 0.5 mm object
])
def test_objects_no_hand_can_grasp_name_the_file_and_units(monkeypatch, capsys, tmp_path, size_file_units, units,
                                                           needle):
    obj = one_box(tmp_path, size=size_file_units)
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(obj), "--units", units, "--out", str(tmp_path / "out"))
    assert_one_line_error(code, err, "box.obj", needle, "check the units")


def test_an_unusual_size_in_given_units_is_a_warning(tmp_path):
    from cgen_tool.objects.loading import load_object

    loaded = load_object(one_box(tmp_path, size=3.0), units="m")
    assert "warning: the object is 300 cm across read in m" in loaded.note


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 3 MB tmpfs at tmp_path/disk (root and a kernel that allows the mount)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("disk-full test needs root to mount a small tmpfs")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"disk-full test: cannot mount a tmpfs here ({done.stderr.strip()})")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=False)


def test_disk_full_during_generate_is_one_line_and_keeps_the_old_result(monkeypatch, capsys, tmp_path, small_tmpfs):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = small_tmpfs / "out"
    assert run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                   *EXPORT_ONLY)[0] == 0
    before = snapshot(out / "obj00")
    free = os.statvfs(small_tmpfs)
    filler = small_tmpfs / "filler"
    filler.write_bytes(b"\0" * max(0, free.f_bavail * free.f_frsize - 64 * 1024))   # leave 64 kB
    code, _, err = run_cli(monkeypatch, capsys, "generate", str(inputs / "obj00.obj"), "--out", str(out), "-n", "2",
                           "--candidates", "1", "--preset", "fast", "--no-previews", "--units", "m")
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert code == 1 and len(errors) == 1 and "Traceback" not in err, err
    assert f"{out / 'obj00'}/" in errors[0] and "No space left on device" in errors[0] and ".partial" not in errors[0]
    assert snapshot(out / "obj00") == before
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "obj00"]


def test_an_immutable_output_folder_is_one_line(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    out = tmp_path / "out"
    out.mkdir()
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(out)], capture_output=True).returncode:
        pytest.skip("immutable-folder test needs chattr +i (root, on ext4 or xfs)")
    try:
        code, _, err = run_cli(monkeypatch, capsys, "generate", str(inputs / "obj00.obj"), "--out", str(out))
        assert_one_line_error(code, err, str(out))
    finally:
        subprocess.run(["chattr", "-i", str(out)], check=True)
    assert list(out.iterdir()) == []


# -- misleading messages and exit statuses -----------------------------------------------

def test_eval_records_a_corrupt_object_and_measures_the_rest(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 2, corrupt=False)
    out = tmp_path / "out"
    assert run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(out), "--source", str(params),
                   *EXPORT_ONLY)[0] == 0
    (out / "obj01" / "object.obj").write_text("v nan nan nan\nv 0 0 0\nv 1 0 0\nf 1 2 3\n")
    code, stdout, err = run_cli(monkeypatch, capsys, "eval", str(out), "--no-simulate")
    assert code == 3, err
    summary = json.loads((out / "eval.json").read_text())
    assert "obj00" in summary and "obj01" not in summary
    assert "object.obj" in summary["failed"]["obj01"] and "NaN" in summary["failed"]["obj01"]
    assert "failed: " in err and "Traceback" not in err


def test_synth_exits_3_when_objects_failed(monkeypatch, capsys, tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nf 1 1 1\n")
    code, _, err = run_cli(monkeypatch, capsys, "synth", "--out", str(tmp_path / "data"), "--objects", str(bad),
                           "--per-object", "1", "--workers", "1")
    assert code == 3, err
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert manifest["totals"]["failed"] == 1


def test_help_documents_the_exit_statuses(monkeypatch, capsys):
    for command in ("generate", "batch", "synth", "eval", "train", "maps", "grab-import"):
        code, stdout, _ = run_cli(monkeypatch, capsys, command, "--help")
        assert code == 0
        assert "3 some objects failed" in " ".join(stdout.split()) and "130 interrupted" in " ".join(stdout.split())


def child_pids(parent: int) -> list[str]:
    """The processes whose parent is ``parent``, from /proc."""
    from proc_table import processes

    return [str(p.pid) for p in processes() if p.parent == parent]


def running(pid: str) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return False


def test_sigint_to_the_batch_main_process_stops_its_workers(tmp_path):
    """Only the main process gets the signal (``kill -INT PID``, not Ctrl-C's process group)."""
    inputs, params = make_inputs(tmp_path, 12, corrupt=False)
    out = tmp_path / "out"
    run = cgen("batch", str(inputs), "--out", str(out), "--source", str(params), "--workers", "2", "--previews",
               start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(p.is_dir() and not p.name.startswith(".") for p in
                                                  (out.iterdir() if out.exists() else [])):
        time.sleep(0.1)
    children = child_pids(run.pid)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    time.sleep(1.0)
    assert children                     # the workers were there to stop
    assert not [pid for pid in children if running(pid)]
    records = json.loads((out / "manifest.json").read_text())["objects"]
    folders = {p.name for p in out.iterdir() if p.is_dir()}
    assert folders == {name for name, r in records.items() if r["status"] == "done"}
    assert all(records[name]["grasps"] == 2 for name in folders)


def test_usd_diagnostics_are_folded_into_one_warning_line(monkeypatch, capsys, tmp_path):
    stage = tmp_path / "refbad.usda"
    stage.write_text('#usda 1.0\n(\n    metersPerUnit = 0.01\n)\ndef Mesh "box" (\n    references = @./missing.usda@\n)\n'
                     "{\n    int[] faceVertexCounts = [3, 3, 3, 3]\n"
                     "    int[] faceVertexIndices = [0, 1, 2, 0, 1, 3, 0, 2, 3, 1, 2, 3]\n"
                     "    point3f[] points = [(0, 0, 0), (6, 0, 0), (0, 6, 0), (0, 0, 6)]\n}\n")
    from cgen_tool.core.errors import CgenWarning
    from cgen_tool.objects.loading import load_object

    with pytest.warns(CgenWarning) as caught:
        loaded = load_object(stage)
    assert loaded.units == "cm"
    messages = [str(w.message) for w in caught]
    assert messages == [f"{stage}: In </box>: Could not open asset @{tmp_path}/missing.usda@ for reference "
                        f"introduced by @{stage}@</box>."]
    assert "stage.cpp" not in capsys.readouterr().err

