"""Reading pickled data files (MANO's models, GRAB's object arrays) without running code.

A pickle names the functions that rebuild its objects, and a plain ``pickle.load`` calls
whatever it names. These unpicklers resolve only an allowlist of ``(module, name)``
pairs, the ones numpy arrays and a few plain containers need; a file naming anything
else is refused with :class:`RefusedGlobal`.
"""

from __future__ import annotations

import codecs
import collections
import pickle
from collections.abc import Mapping
from typing import IO, Any

import numpy as np

try:
    from numpy._core import multiarray as _multiarray
except ImportError:  # numpy < 2
    from numpy.core import multiarray as _multiarray

# What every data pickle may use: numpy arrays (under numpy 1's and numpy 2's module
# names), bytes as Python 3 writes them for protocols < 3 (codecs.encode), and sets.
DATA_GLOBALS: Mapping[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("builtins", "bytes"): bytes,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("_codecs", "encode"): codecs.encode,
}


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle names a global outside the allowlist; the message is ``module.name``."""


class RestrictedUnpickler(pickle.Unpickler):
    """Resolves only the ``(module, name)`` pairs in :attr:`allowed`; a subclass widens it
    or overrides :meth:`resolve` for globals it maps to stand-ins."""

    allowed: Mapping[tuple[str, str], Any] = DATA_GLOBALS

    def resolve(self, module: str, name: str) -> Any | None:
        return self.allowed.get((module, name))

    def find_class(self, module: str, name: str) -> Any:
        found = self.resolve(module, name)
        if found is None:
            raise RefusedGlobal(f"{module}.{name}")
        return found


class ArrayUnpickler(RestrictedUnpickler):
    """What object arrays in ``.npy`` files need: numpy's arrays and a few plain containers."""

    allowed = {**DATA_GLOBALS, ("builtins", "bytearray"): bytearray, ("builtins", "complex"): complex,
               ("builtins", "slice"): slice, ("collections", "OrderedDict"): collections.OrderedDict}


def read_npy(handle: IO[bytes]) -> np.ndarray:
    """One ``.npy`` stream as an array; an object array (a pickled dict, as datasets save
    them with ``np.save``) is unpickled by :class:`ArrayUnpickler`. Raises :class:`RefusedGlobal`
    for a pickle that names anything else, ``ValueError`` for a bad header."""
    start = handle.tell() if handle.seekable() else None
    version = np.lib.format.read_magic(handle)
    if version == (1, 0):
        _, _, dtype = np.lib.format.read_array_header_1_0(handle)
    elif version in ((2, 0), (3, 0)):
        _, _, dtype = np.lib.format.read_array_header_2_0(handle)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject:
        return np.asarray(ArrayUnpickler(handle, encoding="latin1").load())
    if start is None:
        raise ValueError("a numeric .npy stream must be seekable")
    handle.seek(start)
    return np.lib.format.read_array(handle, allow_pickle=False)
