"""The C heap's settings for the offline training commands: keep freed memory for reuse.

Training a grid model allocates and frees the same large NumPy temporaries at every optimiser
step: the reward network's activations, (G * S, 128) floats of about 4 MB each, the policies
and the value tables. glibc's ``malloc`` serves blocks that large with ``mmap`` and hands them
back with ``munmap`` when they are freed (its threshold adapts, up to 32 MiB, but the top of the
heap is trimmed back to the system once more than twice that threshold lies free), so each step
maps fresh pages and pays a page fault per 4 KiB page on first touch. Where a page fault is
dear (a virtual machine's, whose guest pages the host backs lazily) that cost rivals the
arithmetic. :func:`keep_freed_memory` raises glibc's mmap threshold to :data:`MMAP_THRESHOLD`
and its trim threshold to :data:`TRIM_THRESHOLD` (``mallopt(3)``, the same settings as the
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` environment variables), so freed
blocks stay in the heap and the next step reuses pages already mapped. The arithmetic, and so
every trained parameter, is unchanged to the last bit; what changes is that a training process
keeps up to :data:`TRIM_THRESHOLD` of freed heap instead of returning it at once.

Only the offline commands that train call it (``intentd train``, ``intentd eval``, ``intentd
bench grid`` and the worker processes they start); the daemon keeps the C library's defaults.
Elsewhere than glibc (musl, macOS) it does nothing and says so.
"""
from __future__ import annotations

import ctypes
import platform

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "keep_freed_memory", "is_kept"]

#: Blocks up to this size come from the heap, not from their own mapping (bytes).
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc refuses more than 32 MiB on some versions
#: Free memory at the top of the heap up to this size is kept, not trimmed (bytes).
TRIM_THRESHOLD = 256 * 1024 * 1024

# mallopt's parameter numbers (glibc's <malloc.h>)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_kept = False


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds for this process (see the module's docstring).
    Returns whether they are set: False where the C library is not glibc. Idempotent."""
    global _kept
    if _kept:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success; the mmap threshold first, since setting it fixes the
    # adaptive thresholds at their configured values
    _kept = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return _kept


def is_kept() -> bool:
    """Whether :func:`keep_freed_memory` has set the thresholds in this process."""
    return _kept
