"""The options by which a command asks for process-wide settings (the library makes none unasked)."""

import click

#: --deterministic/--nondeterministic, for the commands that train.
deterministic_option = click.option(
    "--deterministic/--nondeterministic",
    default=True,
    show_default=True,
    help="torch.use_deterministic_algorithms for the whole process: one seed gives the same losses bit for "
    "bit and --resume ends as an uninterrupted run does; no cost measured on the CPU (docs/benchmarks.md). "
    "--nondeterministic leaves torch's default kernels, some of which (on CUDA) accumulate in a varying order.",
)

_RETAIN_HELP = {
    "train": "Keep freed memory on glibc's heap (dsgnet/train/allocator.py), so a CPU step's large tensors "
    "reuse it instead of faulting in fresh pages: 1.41x a cycle step and 1.15x without on 2 threads "
    "(docs/benchmarks.md). The process then holds its peak memory until it exits. "
    "--release-freed-memory: glibc's default. Linux with glibc only; elsewhere it changes nothing.",
    "decode": "Keep freed memory on glibc's heap (dsgnet/train/allocator.py), so decoding's large CPU tensors "
    "reuse it instead of faulting in fresh pages; the process then holds its peak memory until it exits. "
    "--release-freed-memory: glibc's default. Linux with glibc only; elsewhere it changes nothing.",
}


def retain_freed_memory_option(kind):
    """--retain-freed-memory/--release-freed-memory with the help of ``kind``: "train" or "decode"."""
    return click.option("--retain-freed-memory/--release-freed-memory", default=True, show_default=True,
                        help=_RETAIN_HELP[kind])  # fmt: skip


def apply_retain_freed_memory(retain):
    """What --retain-freed-memory asks, for the commands that do not train (a training run does it itself)."""
    if retain:
        from dsgnet.train import allocator

        allocator.retain_freed_memory()
