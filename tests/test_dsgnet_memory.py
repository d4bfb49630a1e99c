"""dsgnet.train.allocator: freed blocks stay on the heap, so the next large tensor faults in no pages."""

import resource
import subprocess
import sys

import pytest
import torch

_MIB64 = 64 << 20  # over glibc's largest default mmap threshold (32 MiB)


def _faults_of_fresh_tensors(n_bytes, rounds=3):
    """Page faults while allocating, filling and freeing ``rounds`` tensors of ``n_bytes``, after a warm-up.

    The warm-up is several rounds: an aligned request is a little larger than the block
    the previous one freed, so the heap grows until freed neighbours coalesce.
    """
    for _ in range(10):
        torch.ones(n_bytes // 4)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        torch.ones(n_bytes // 4)  # written through: every page is touched
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def _faults_in_a_fresh_process(retain):
    """The faults of :func:`_faults_of_fresh_tensors` in a new interpreter, as a training process starts."""
    here = __file__.rsplit("/", 1)[0]
    script = (f"import sys; sys.path.insert(0, {here!r}); import test_dsgnet_memory as t; "
              "from dsgnet.train import allocator; "
              f"assert allocator.retain_freed_memory() if {retain} else True; "
              f"print(t._faults_of_fresh_tensors({_MIB64}))")
    return int(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_retained_memory_is_reused_where_the_default_faults_in_every_tensor():
    pages = _MIB64 // resource.getpagesize()
    assert _faults_in_a_fresh_process(retain=False) > 2 * pages  # glibc's default: each tensor mapped afresh
    assert _faults_in_a_fresh_process(retain=True) < pages // 10  # the heap block is reused
