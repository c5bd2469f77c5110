"""Forked workers: they inherit what the jobs share, and not the parent's signal handlers (a
pool closing with SIGTERM once waited forever on a worker whose inherited handler never ran)."""

from __future__ import annotations

import signal

import torch

from cgen_tool.core.cancel import CancelToken, cancel_on_signals
from cgen_tool.core.forking import forked_map


def _dispositions(shared: int, item: int) -> tuple[int, bool, bool]:
    return (shared + item, signal.getsignal(signal.SIGTERM) is signal.SIG_DFL,
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN)


def test_workers_share_the_inherited_value_and_die_on_sigterm_under_the_cli_handlers():
    with cancel_on_signals(CancelToken(), signal.SIGINT, signal.SIGTERM):
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL           # the parent cancels instead
        results = forked_map(_dispositions, [1, 2, 3, 4], 10, processes=2)
    assert results == [(11, True, True), (12, True, True), (13, True, True), (14, True, True)]


def _threads(shared: int, item: int) -> tuple[int, int]:
    return shared + item, torch.get_num_threads()


def test_jobs_run_here_on_one_torch_thread_and_the_threads_come_back():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert forked_map(_threads, [1, 2], 10, processes=1) == [(11, 1), (12, 1)]   # here, one after another
        assert forked_map(_threads, [1, 2], 10, processes=2) == [(11, 1), (12, 1)]   # in workers
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
