"""The Python side of a ring a loop in C fills (ring.h): its memory, and reading it in blocks."""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from hil import native

SOURCES = [Path(__file__).with_name("ring.c")]
HEADER = 192


def _lib() -> ctypes.CDLL:
    lib = native.load("ring", SOURCES)
    lib.ring_init.argtypes = (ctypes.c_void_p, ctypes.c_uint64, ctypes.c_uint64)
    lib.ring_read.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint64)
    lib.ring_read.restype = ctypes.c_uint64
    lib.ring_lost.argtypes = (ctypes.c_void_p,)
    lib.ring_lost.restype = ctypes.c_uint64
    if lib.ring_header_size() != HEADER:
        raise native.NativeBuildError(f"ring.h: a header of {lib.ring_header_size()} bytes, {HEADER} expected")
    return lib


class Ring:
    """`capacity` entries of numpy `dtype`, filled by C (`address` is its hil_ring *)."""

    def __init__(self, dtype: np.dtype, capacity: int, chunk: int = 4096):
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        self._lib = _lib()
        # written through now: a real-time loop locks its memory (mlockall), and pages first
        # touched under that lock cost every thread of the process a wait
        self._memory = np.ones(HEADER + self.capacity * self.dtype.itemsize + 64, np.uint8)
        base = self._memory.ctypes.data
        self.address = base + (-base) % 64  # the indexes on their own cache lines
        self._lib.ring_init(self.address, self.capacity, self.dtype.itemsize)
        self._out = np.ones(min(chunk, self.capacity), self.dtype)

    def read(self) -> np.ndarray:
        """The entries pushed since the last read (a copy), oldest first."""
        parts = []
        while True:
            n = self._lib.ring_read(self.address, self._out.ctypes.data, self._out.size)
            parts.append(self._out[:n].copy())
            if n < self._out.size:
                return parts[0] if len(parts) == 1 else np.concatenate(parts)

    @property
    def lost(self) -> int:
        """Entries the producer dropped because the ring was full."""
        return int(self._lib.ring_lost(self.address))
