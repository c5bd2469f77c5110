"""One way to run many independent tasks (one object each) in parallel.

The contract every executor keeps (batch, synthesis and evaluation use it; the Ray
executor of the distributed batch is a second implementation):

- ``map_unordered(function, tasks, cancel)`` yields ``(index, outcome)`` as each task
  finishes; ``outcome`` is the function's result or a :class:`Failure` saying why there
  is none. A task never takes the others down with it.
- ``function`` is a module-level function (it is pickled by name) and the tasks are
  picklable; what every task of a process shares (a model, a solver) is built once per
  process by ``initializer(*initargs)``.
- A worker process that dies (killed for memory, a crash in a native library) costs only
  the tasks it was running: they run again in a fresh pool, each alone, and a task that
  kills its worker :data:`MAX_CRASHES` times is a :class:`Failure`.
- ``cancel`` (a :class:`~cgen_tool.core.cancel.CancelToken`, from any thread) stops the
  run within a fraction of a second: running workers are terminated, and
  :class:`~cgen_tool.core.cancel.Cancelled` is raised to the caller, who still has
  every outcome yielded before it.

Processes start with ``spawn``: a worker inherits no torch thread pool, OpenMP state,
Open3D or pybullet client from its parent. Each runs ``threads`` torch threads, by
default the cores divided among the workers, so that the workers add up to the machine.
(The one place that forks is :mod:`cgen_tool.core.forking`, inside one object's work.)
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from cgen_tool.core.cancel import CancelToken

Task = TypeVar("Task")
MAX_CRASHES = 2
POLL_S = 0.2     # how often a waiting run looks at its cancel token


@dataclass(frozen=True)
class Failure:
    """Why a task has no result: its exception, or its worker's death."""

    error: str

    @classmethod
    def of(cls, exc: BaseException) -> "Failure":
        return cls(f"{exc.__class__.__name__}: {exc}")


class Executor(Protocol):
    workers: int
    shares_files: bool     # whether tasks see the caller's files (a local pool) or not (a cluster)

    def map_unordered(self, function: Callable[[Task], Any], tasks: Sequence[Task],
                      cancel: CancelToken | None = None) -> Iterator[tuple[int, Any]]: ...


def after_crash(index: int, crashes: Counter[int], queue: list[int]) -> Failure | None:
    """Count a worker's death while running task ``index``: queue the task to run again
    (None), or, after :data:`MAX_CRASHES` deaths, give it up (its :class:`Failure`)."""
    crashes[index] += 1
    if crashes[index] < MAX_CRASHES:
        queue.insert(0, index)
        return None
    return Failure("the worker process died while running this task")


def threads_per_worker(workers: int) -> int:
    """The machine's cores shared out among ``workers`` processes, at least one each."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


class SerialExecutor:
    """Every task here, one after another: for one worker, and for tests. ``initializer``
    runs once, in this process; with ``threads``, torch runs that many while the tasks run."""

    workers = 1
    shares_files = True

    def __init__(self, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 threads: int | None = None) -> None:
        self._initializer, self._initargs, self._ready = initializer, initargs, False
        self.threads = threads

    def map_unordered(self, function: Callable[[Task], Any], tasks: Sequence[Task],
                      cancel: CancelToken | None = None) -> Iterator[tuple[int, Any]]:
        import torch

        before = torch.get_num_threads()
        if self.threads:
            torch.set_num_threads(self.threads)
        try:
            if not self._ready and self._initializer is not None:
                self._initializer(*self._initargs)
            self._ready = True
            for index, task in enumerate(tasks):
                if cancel is not None:
                    cancel.raise_if_cancelled()
                try:
                    outcome = function(task)
                except Exception as exc:
                    outcome = Failure.of(exc)
                yield index, outcome
        finally:
            torch.set_num_threads(before)


def _bootstrap(threads: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """First thing in each worker: Ctrl-C is the parent's to handle (it stops the workers),
    a worker must not outlive its parent (Linux: SIGTERM when the parent dies), and torch
    gets its share of the cores."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    import torch

    torch.set_num_threads(threads)
    if initializer is not None:
        initializer(*initargs)


class LocalPool:
    """Tasks in ``workers`` spawned processes on this machine (see the module docstring).

    ``tasks_per_worker`` replaces a worker after that many tasks: a long synthesis run's
    workers grow by about 1 GB an hour otherwise."""

    shares_files = True

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 threads: int | None = None, tasks_per_worker: int | None = None) -> None:
        self.workers = workers
        self.threads = threads or threads_per_worker(workers)
        self._initializer, self._initargs, self._tasks_per_worker = initializer, initargs, tasks_per_worker

    def map_unordered(self, function: Callable[[Task], Any], tasks: Sequence[Task],
                      cancel: CancelToken | None = None) -> Iterator[tuple[int, Any]]:
        queue: list[int] = list(range(len(tasks)))
        crashes: Counter[int] = Counter()
        context = multiprocessing.get_context("spawn")

        def may_start(index: int, running: dict[Future, int]) -> bool:
            if crashes[index] or any(crashes[other] for other in running.values()):
                return not running        # after a crash, suspects run alone
            return len(running) < self.workers

        while queue:
            pool = ProcessPoolExecutor(self.workers, mp_context=context, initializer=_bootstrap,
                                       initargs=(self.threads, self._initializer, self._initargs),
                                       max_tasks_per_child=self._tasks_per_worker)
            running: dict[Future, int] = {}
            broken = False
            try:
                while (queue and not broken) or running:
                    while queue and not broken and may_start(queue[0], running):
                        try:
                            running[pool.submit(function, tasks[queue[0]])] = queue[0]
                        except BrokenProcessPool:   # a worker died since the last wait: its task is found below
                            broken = True
                            break
                        queue.pop(0)
                    finished, _ = wait(running, timeout=POLL_S, return_when=FIRST_COMPLETED)
                    if cancel is not None:
                        cancel.raise_if_cancelled()
                    for future in finished:
                        index = running.pop(future)
                        try:
                            outcome = future.result()
                        except BrokenProcessPool:
                            broken = True
                            outcome = after_crash(index, crashes, queue)
                            if outcome is None:
                                continue
                        except Exception as exc:
                            outcome = Failure.of(exc)
                        yield index, outcome
                    if broken:            # the others' work died with the pool: run it again
                        queue[:0] = sorted(running.values())
                        running.clear()
            except BaseException:
                _terminate(pool)
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now (cancelled, interrupted or abandoned by its consumer)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    deadline = time.monotonic() + 5.0
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))


def local_executor(workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                   threads: int | None = None, tasks_per_worker: int | None = None) -> Executor:
    """:class:`SerialExecutor` for one worker, :class:`LocalPool` for more. ``threads``:
    torch threads a task runs with (default: a worker's share of the cores; in one
    process, whatever the caller has)."""
    if workers <= 1:
        return SerialExecutor(initializer, initargs, threads)
    return LocalPool(workers, initializer, initargs, threads, tasks_per_worker)


@dataclass(frozen=True)
class ExecutorChoice:
    """Where a run's tasks go, as the user chose it: ``local`` (this machine's process pool)
    or ``ray`` (a Ray cluster at ``address``: ``auto``, ``HOST:PORT``, or None for a private
    runtime on this machine)."""

    kind: str = "local"
    address: str | None = None

    def build(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = (),
              threads: int | None = None, tasks_per_worker: int | None = None) -> Executor:
        """The executor; on Ray, one worker per cluster CPU, one torch thread each."""
        if self.kind == "local":
            return local_executor(workers, initializer, initargs, threads, tasks_per_worker)
        if self.kind == "ray":
            from cgen_tool.core.ray_pool import RayPool

            return RayPool(None, initializer, initargs, threads=1, address=self.address, cpus=workers)
        raise ValueError(f"unknown executor {self.kind!r}")


@contextmanager
def running_on(executor: Executor | ExecutorChoice | None, workers: int,
               initializer: Callable[..., None] | None = None, initargs: tuple = (), threads: int | None = None,
               tasks_per_worker: int | None = None) -> Iterator[Executor]:
    """The executor a run was given, or the one its choice (default: local) builds, closed
    afterwards (a Ray connection it opened is ended); a given executor is the caller's."""
    if executor is not None and not isinstance(executor, ExecutorChoice):
        yield executor
        return
    built = (executor or ExecutorChoice()).build(workers, initializer, initargs, threads, tasks_per_worker)
    try:
        yield built
    finally:
        close = getattr(built, "close", None)
        if close is not None:
            close()


def in_order(outcomes: Iterator[tuple[int, Any]], count: int) -> Iterator[tuple[int, Any]]:
    """``map_unordered``'s outcomes handed on in task order, each as soon as all before it are in."""
    waiting: dict[int, Any] = {}
    following = 0
    for index, outcome in outcomes:
        waiting[index] = outcome
        while following in waiting:
            yield following, waiting.pop(following)
            following += 1
    for index in sorted(waiting):
        yield index, waiting[index]
