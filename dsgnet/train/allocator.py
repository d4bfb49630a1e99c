"""Keep freed memory in the process, so large CPU tensors do not fault in fresh pages.

A DSG-Net training step on the CPU allocates and frees hundreds of megabytes: the part
VAE's vertex-major features of a batch, (5402, parts, channels), are 40-80 MB each.
glibc serves every block over its mmap threshold (dynamic, at most 32 MiB) with a fresh
``mmap`` and unmaps it on ``free``, so the next step's tensor of the same size faults in
and zeroes new pages: about 150,000 page faults and a quarter of a cycle step's time in
the kernel (benchmarks/bench_training.py prints both). Raising the threshold keeps those
blocks on the heap, where freed memory is reused; not trimming the heap keeps it there.
The cost is a process that holds its peak memory until it exits, which suits a training
or decoding process. Nothing in the library calls it unasked: a training run does when
``Options.retain_freed_memory`` is set, the ``dsgnet`` commands by their
``--retain-freed-memory`` flag (the default).
"""

import ctypes
import ctypes.util
import functools
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.cache
def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") else None
    except OSError:  # musl or another libc without the symbol
        return None


def retain_freed_memory(threshold=1 << 30):
    """Serve allocations up to ``threshold`` bytes from glibc's heap and never trim it.

    Returns True when glibc accepted both settings; False on other platforms or C
    libraries, where it changes nothing. Applies to the whole process from now on.
    """
    libc = _libc()
    if libc is None:
        return False
    threshold = min(int(threshold), 2**31 - 1)  # mallopt takes an int
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, threshold)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
