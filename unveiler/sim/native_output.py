"""Silence what pybullet's C code prints straight to the process's output descriptors.

pybullet writes ``pybullet build time: ...`` to file descriptor 2 when it is imported, and
``argv[0]=`` to descriptor 1 when a ``BulletClient`` connects, from C: ``contextlib.redirect_stdout``
only swaps Python's ``sys.stdout`` and cannot catch either, and no pybullet option turns them off.
So both descriptors are pointed at the null device for the duration, after flushing Python's and
C's buffers (otherwise a buffered C line would be written out after they are restored). Python
exceptions raised inside the block propagate after the descriptors are restored, so errors still
show.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

_DESCRIPTORS = (1, 2)


def _flush_all() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):  # a closed or replaced stream
            stream.flush()
    with contextlib.suppress(OSError, AttributeError):  # no C library to reach (not expected on Linux or macOS)
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def silenced_native_output() -> Iterator[None]:
    """Within the block, nothing written to file descriptors 1 and 2 reaches the terminal."""
    _flush_all()
    saved: dict[int, int] = {}
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in _DESCRIPTORS:
            with contextlib.suppress(OSError):  # a descriptor that is not open: nothing to silence
                saved[fd] = os.dup(fd)
                os.dup2(devnull, fd)
        yield
    finally:
        _flush_all()
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)
