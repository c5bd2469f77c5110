"""Batch, evaluation and synthesis on a real Ray runtime (two CPUs on this machine): the
same results as the local executor, a killed worker's task retried, failures recorded,
a head started with ``ray start`` reached through ``--address``, and clear errors."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_run import assert_one_line_error, run_cli
from test_batch import make_inputs

from cgen_tool.app.batch import ParamsSource, run_batch
from cgen_tool.core.executor import ExecutorChoice, SerialExecutor
from cgen_tool.results.folder import ExportOptions

ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'cgen-tool[ray]' (make test installs it)")
RAY = ExecutorChoice("ray")
NO_PREVIEWS = ExportOptions(previews=False)


@pytest.fixture(scope="module")
def ray_runtime():
    """One private Ray runtime for the module: two CPUs, no dashboard."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])   # the crashing source below travels by value
    yield
    ray.shutdown()


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def records(out: Path) -> dict[str, dict]:
    found = json.loads((out / "manifest.json").read_text())["objects"]
    return {name: {k: v for k, v in r.items() if k != "seconds"} for name, r in found.items()}


@dataclass(frozen=True)
class KillsItsWorkerOnce:
    """Grasps from parameter files, read on the worker; SIGKILLs the worker process running
    ``victim`` the first time, as the OOM killer would."""

    folder: Path
    marker: Path
    victim: str = "obj01"

    def describe(self, out_dir: Path) -> dict:
        return {"source": "test"}

    def files(self) -> dict:
        return {}

    def grasps(self, obj, name, worker):
        from exporters.params import read_params

        if name == self.victim and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return read_params(self.folder / f"{name}.json")


def test_a_batch_on_ray_writes_what_the_local_executor_writes_though_a_worker_is_killed(ray_runtime, tmp_path):
    inputs, params = make_inputs(tmp_path, 3)          # and a corrupt file
    marker = tmp_path / "killed"
    local = run_batch(inputs, tmp_path / "local", ParamsSource(params), NO_PREVIEWS, executor=SerialExecutor())
    on_ray = run_batch(inputs, tmp_path / "ray", KillsItsWorkerOnce(params, marker), NO_PREVIEWS, executor=RAY)
    assert marker.exists()                                   # a worker did die, and its task ran again
    assert (on_ray.done, on_ray.failed, on_ray.exit_status) == (local.done, local.failed, 3) == (3, 1, 3)
    assert records(tmp_path / "ray") == records(tmp_path / "local")
    assert "broken.ply" in records(tmp_path / "ray")["broken"]["error"]
    for name in ("obj00", "obj01", "obj02"):
        assert folder_bytes(tmp_path / "ray" / name) == folder_bytes(tmp_path / "local" / name)


def test_generation_on_ray_gives_the_local_grasps_for_the_same_seed(ray_runtime, tmp_path):
    from cgen_tool.app.batch import GenerateSource
    from cgen_tool.generation.pipeline import GenerateRequest

    inputs, _ = make_inputs(tmp_path, 1, corrupt=False)
    source = GenerateSource(GenerateRequest(samples=1, seed=5, preset="fast", candidates=1.0))
    run_batch(inputs, tmp_path / "local", source, NO_PREVIEWS, executor=SerialExecutor())
    run_batch(inputs, tmp_path / "ray", source, NO_PREVIEWS, executor=RAY)
    local, on_ray = (json.loads((tmp_path / where / "obj00" / "grasps.json").read_text()) for where in ("local", "ray"))
    assert on_ray == local and len(local["grasps"]) == 1


def test_evaluation_on_ray_matches_and_fills_the_local_cache(ray_runtime, tmp_path):
    from test_evaluation import box_under_the_palm

    from cgen_tool.evaluation import report as evaluation

    box, touching, away = box_under_the_palm()
    items = [("touching", box, [touching, touching]), ("away", box, [away])]
    local = evaluation.evaluate_objects(items, simulate=False)
    cache = tmp_path / "cache"
    on_ray = evaluation.evaluate_objects(items, simulate=False, cache=cache, executor=RAY)
    assert list(on_ray) == list(local)
    for name in local:
        assert on_ray[name] == pytest.approx(local[name])
    assert len(list(cache.glob("*.npz"))) == 2              # measured there, stored here


def test_synthesis_on_ray_ships_the_mesh_file(ray_runtime, tmp_path):
    import trimesh

    from cgen_tool.synth.runner import synthesise_dataset
    from cgen_tool.synth.store import resolve_objects

    mesh = tmp_path / "meshes" / "block.obj"
    mesh.parent.mkdir()
    trimesh.creation.box([0.06, 0.05, 0.07]).export(mesh)
    (tmp_path / "meshes" / "bad.obj").write_text("v 0 0 0\nf 1 1 1\n")
    specs = resolve_objects([str(tmp_path / "meshes")])
    small = {"batch": 8, "max_rounds": 1, "refine_steps": 10, "push_steps": 5, "sdf_resolution": 32,
             "sdf_max_resolution": 32}      # the shipping is under test, not the synthesis: keep it short
    manifest = synthesise_dataset(tmp_path / "data", specs, per_object=1, workers=2, config=small, progress=False,
                                  executor=RAY)
    objects = manifest["objects"]
    assert objects["bad"]["status"] == "failed" and "bad.obj" in objects["bad"]["error"]
    assert objects["block"]["status"] == "done", objects["block"]
    assert (tmp_path / "data" / objects["block"]["file"]).is_file()
    assert objects["block"]["spec"]["path"] == str(mesh)      # the driver's path, not the worker's copy


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cgen_process(*args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cgen_tool.app.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_a_batch_against_a_head_started_with_ray_start(tmp_path):
    inputs, params = make_inputs(tmp_path, 2)
    port = free_port()
    head = subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", "--head", f"--port={port}",
                             "--num-cpus=1", "--include-dashboard=false", "--block", "--disable-usage-stats"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.5)
        done = cgen_process("batch", str(inputs), "--out", str(tmp_path / "out"), "--source", str(params),
                            "--no-previews", "--executor", "ray", "--address", f"127.0.0.1:{port}", timeout=240)
        assert done.returncode == 3, done.stderr            # the corrupt file failed, the others are done
        found = records(tmp_path / "out")
        assert [found[n]["status"] for n in ("obj00", "obj01", "broken")] == ["done", "done", "failed"]
    finally:   # the head's processes share its process group; SIGTERM would take `ray start` 40 s to honour
        os.killpg(head.pid, signal.SIGKILL)
        head.wait(timeout=60)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.killpg(head.pid, signal.SIGKILL)          # whatever of the cluster is still alive
            except ProcessLookupError:
                break
            time.sleep(0.2)


def test_an_unreachable_address_is_one_line_within_30_s(tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    started = time.monotonic()
    done = cgen_process("batch", str(inputs), "--out", str(tmp_path / "out"), "--source", str(params),
                        "--executor", "ray", "--address", f"127.0.0.1:{free_port()}", timeout=60)
    assert time.monotonic() - started < 30
    assert_one_line_error(done.returncode, done.stderr, "cannot reach a Ray head there", "ray start --head")
    assert not (tmp_path / "out" / "obj00").exists()


def test_without_ray_installed_the_error_says_how_to_install_it(monkeypatch, capsys, tmp_path):
    inputs, params = make_inputs(tmp_path, 1, corrupt=False)
    monkeypatch.setitem(sys.modules, "ray", None)            # `import ray` now fails, as where it is not installed
    code, _, err = run_cli(monkeypatch, capsys, "batch", str(inputs), "--out", str(tmp_path / "out"),
                           "--source", str(params), "--executor", "ray")
    assert_one_line_error(code, err, "pip install 'cgen-tool[ray]'")


def test_a_cancel_stops_a_ray_batch_and_keeps_what_finished(ray_runtime, tmp_path):
    from cgen_tool.core.cancel import CancelToken

    inputs, params = make_inputs(tmp_path, 6, corrupt=False)
    cancel = CancelToken()

    class CancelAfterFirst:           # a progress bar whose user presses Cancel as the first object lands
        def __init__(self, **_):
            pass

        def update(self, n=1):
            cancel.cancel()

        def set_postfix_str(self, text):
            pass

        def close(self):
            pass

    out = tmp_path / "out"
    summary = run_batch(inputs, out, ParamsSource(params), NO_PREVIEWS, executor=RAY, cancel=cancel,
                        progress=CancelAfterFirst)
    assert summary.interrupted and summary.exit_status == 130
    done = {name for name, r in records(out).items() if r["status"] == "done"}
    assert 1 <= len(done) < 6
    assert {p.name for p in out.iterdir() if p.is_dir()} == done    # no folder the manifest does not vouch for
