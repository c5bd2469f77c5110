"""Fixtures shared by several test modules."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from synthetic_mano import mano_left, synthetic_right, write_mano


@pytest.fixture(autouse=True, scope="session")
def private_cache(tmp_path_factory: pytest.TempPathFactory):
    """Every test run starts from an empty cache of its own, never the user's (nor an earlier run's)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CGEN_TOOL_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def one_thread():
    """Small tensors run faster (and steadier on a shared machine) on one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def mano_data() -> dict:
    """The arrays of a synthetic MANO_RIGHT.pkl."""
    return synthetic_right()


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory: pytest.TempPathFactory, mano_data: dict) -> Path:
    """A folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl made from ``mano_data``."""
    folder = tmp_path_factory.mktemp("mano")
    write_mano(folder / "MANO_RIGHT.pkl", mano_data)
    write_mano(folder / "MANO_LEFT.pkl", mano_left(mano_data))
    return folder
