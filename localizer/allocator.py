"""Process-wide memory-allocator tuning for CPU inference and training (glibc only).

torch allocates its CPU tensors with the C library's ``malloc``. By default glibc hands freed memory back
to the operating system and asks for it again on the next allocation, so every large temporary (an FFT
spectrum of a batch of feature maps is some tens of MB) is page-faulted in afresh: on this project's
machine that is about half the time of the contrastive batch's correlation (``benchmarks/correlation.py``
shows both). Keeping a reserve at the top of the heap (``M_TOP_PAD``) lets freed memory be reused instead.
This is what the preloaded allocators that PyTorch's CPU tuning guides recommend (jemalloc, tcmalloc) do,
without a dependency.

The ``g2s`` command applies it at start (``G2S_MALLOC_TUNING=0`` turns it off); a library user calls
:func:`keep_freed_memory` where they want it. The cost: up to ``reserve_mb`` of freed memory stays resident.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX = -1, -2, -4  # glibc's mallopt parameter numbers (malloc.h)
ENV_SWITCH = "G2S_MALLOC_TUNING"


def keep_freed_memory(reserve_mb: int = 1024) -> bool:
    """Ask glibc to keep ``reserve_mb`` at the top of the heap when memory is freed. -> whether it took effect."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(_M_MMAP_MAX, 0)  # large blocks from the heap too, not from mmap (returned at every free)
    ok &= mallopt(_M_TRIM_THRESHOLD, int(reserve_mb) << 20)  # hand memory back only past this much free at the top
    ok &= mallopt(_M_TOP_PAD, 64 << 20)  # grow the heap in steps of 64 MB
    return bool(ok)


def tune_from_environment() -> bool:
    """:func:`keep_freed_memory` unless ``G2S_MALLOC_TUNING=0``."""
    if os.environ.get(ENV_SWITCH, "1").strip() in ("0", "false", "no", "off"):
        return False
    return keep_freed_memory()
