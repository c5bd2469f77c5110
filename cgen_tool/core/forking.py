"""Many small CPU-bound jobs, split over forked processes.

Generation's two slow steps are dozens of independent jobs that neither threads nor
torch's own parallelism speed up: the contact solver's tensors are too small for two
threads to share an operation, and pybullet holds the interpreter while it steps. Forked
workers inherit what the jobs share (a solver, an object's convex decomposition) without
pickling it, and each runs one torch thread.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import torch

Item = TypeVar("Item")
Result = TypeVar("Result")

_SHARED: dict[str, Any] = {}   # in each forked worker: what its jobs share


def _start(shared: Any) -> None:
    # A fork inherits the parent's Python signal handlers (the CLI's cancel-on-SIGTERM). Those
    # only run in a main thread that wakes up: a worker idle on its task queue, whose other
    # thread took the pool's closing SIGTERM, never did, and the pool waited for it forever.
    # Workers die on SIGTERM and leave Ctrl-C to the parent, which stops the pool.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _SHARED["shared"] = shared
    torch.set_num_threads(1)


def _call(job: tuple[Callable[[Any, Any], Any], Any]) -> Any:
    function, item = job
    return function(_SHARED["shared"], item)


def default_processes() -> int:
    """As many workers as torch has threads: the cores a caller left to this process."""
    return torch.get_num_threads()


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread inside the context, as in a worker, and as many as before after it.
    A second thread on these small tensors spins more than it computes: 3 contact maps of the
    mug solved in 8.0-12.4 s on one thread, 10.3-12.4 s on two, which used 20-25 s of CPU (2
    idle cores); with two other jobs on the cores, 15.2 s against 36.7 s."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def forked_map(function: Callable[[Any, Item], Result], items: Sequence[Item], shared: Any,
               processes: int | None = None) -> list[Result]:
    """``[function(shared, item) for item in items]``, in order, over up to ``processes``
    forked workers (default :func:`default_processes`). ``function`` is pickled by name, so it
    must be a module-level function; ``shared`` is inherited, never pickled. With fewer than
    two workers or items, or inside a daemonic process (a pool's worker may not fork), the
    jobs run here, one after another, on one torch thread (:func:`one_torch_thread`)."""
    processes = default_processes() if processes is None else processes
    if processes < 2 or len(items) < 2 or multiprocessing.current_process().daemon:
        with one_torch_thread():
            return [function(shared, item) for item in items]
    with multiprocessing.get_context("fork").Pool(min(processes, len(items)), _start, (shared,)) as pool:
        return pool.map(_call, [(function, item) for item in items], chunksize=1)
