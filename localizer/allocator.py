"""Process-wide memory-allocator tuning for CPU inference and training (glibc only).

torch allocates its CPU tensors with the C library's ``malloc``. By default glibc hands freed memory back
to the operating system and asks for it again on the next allocation, so every large temporary (an FFT
spectrum of a batch of feature maps is some tens of MB) is page-faulted in afresh: on this project's
machine that is about a third of the time of the contrastive batch's correlation (``benchmarks/correlation.py``
shows both). Serving blocks up to 32 MB from the heap and keeping freed memory at its top lets it be reused instead.
This is what the preloaded allocators that PyTorch's CPU tuning guides recommend (jemalloc, tcmalloc) do,
without a dependency.

The ``g2s`` command applies it at start, ``g2s train`` for every block (``G2S_MALLOC_TUNING=0`` turns it off); a library user calls
:func:`keep_freed_memory` where they want it. The cost: up to ``reserve_mb`` of freed memory stays resident.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -2, -3, -4  # glibc's mallopt parameters (malloc.h)
ENV_SWITCH = "G2S_MALLOC_TUNING"


def keep_freed_memory(reserve_mb: int = 1024, every_block: bool = False) -> bool:
    """Ask glibc to serve blocks up to 32 MB from the heap and keep up to ``reserve_mb`` of freed memory at its
    top for reuse; ``every_block``: all blocks, however large (training: faster, more memory). -> whether it took effect."""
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
    # Blocks up to 32 MB (glibc's largest threshold) from the heap, where freed ones are reused, not from mmap,
    # which returns them at every free. Larger ones stay with mmap, except for training (every_block): taking
    # every block from the heap speeds the contrastive batch but fragments a long refine's heap (docs/benchmarks.md).
    ok = mallopt(_M_MMAP_MAX, 0) if every_block else mallopt(_M_MMAP_THRESHOLD, 32 << 20)
    ok &= mallopt(_M_TRIM_THRESHOLD, int(reserve_mb) << 20)  # hand memory back only past this much free at the top
    ok &= mallopt(_M_TOP_PAD, 64 << 20)  # grow the heap in steps of 64 MB
    return bool(ok)


def tune_from_environment(every_block: bool = False) -> bool:
    """:func:`keep_freed_memory` unless ``G2S_MALLOC_TUNING=0``."""
    if os.environ.get(ENV_SWITCH, "1").strip() in ("0", "false", "no", "off"):
        return False
    return keep_freed_memory(every_block=every_block)
