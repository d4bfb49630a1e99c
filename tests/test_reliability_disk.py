"""Issue 15: a real full disk (a small tmpfs) and a real size limit, not a patched writer.

The tmpfs tests need to mount (root with CAP_SYS_ADMIN; skipped otherwise); the
RLIMIT_FSIZE test runs anywhere on Linux (writes past the limit fail with EFBIG).
"""

import contextlib
import os
import subprocess
import sys
import textwrap

import pytest
from test_preprocess import template_chair
from test_reliability_cli import invoke

from acapkit import shards
from acapkit.cli import main
from pipelines.cli import WRITE_FAILED


@contextlib.contextmanager
def small_disk(path, size):
    """A tmpfs of ``size`` (mount's syntax, "600k") at ``path``; skips the test if it cannot mount."""
    path.mkdir()
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root on Linux")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()})")
    try:
        yield lambda new_size: subprocess.run(["mount", "-o", f"remount,size={new_size}", str(path)], check=True)
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _files(folder):
    return sorted(os.path.relpath(os.path.join(r, n), folder) for r, _, names in os.walk(folder) for n in names)


@pytest.fixture(scope="module")
def two_chairs(tmp_path_factory):
    root = tmp_path_factory.mktemp("two")
    template_chair(str(root / "chair_a"))
    template_chair(str(root / "chair_b"), bend=0.2)
    return root


def test_preprocess_on_a_full_tmpfs_stops_with_one_line_and_resumes(two_chairs, tmp_path):
    disk = tmp_path / "disk"
    with small_disk(disk, "1m") as resize:
        out = disk / "out"
        args = ["preprocess", two_chairs, "--out", out, "--workers", "1", "-q"]
        result = invoke(main, *args)
        assert result.exit_code == WRITE_FAILED, result.output
        (line,) = result.output.strip().splitlines()
        assert "No space left on device" in line and "finished work is kept" in line
        assert not any(".tmp." in name or "staging" in name for name in _files(out))  # no half files
        assert not (out / "manifest.json").exists()
        resize("64m")
        result = invoke(main, *args)
        assert result.exit_code == 0, result.output
        assert shards.open_shards(out).verify() == [] and len(shards.open_shards(out)) == 2


def test_shards_that_do_not_fit_leave_the_previous_set(two_chairs, tmp_path):
    disk = tmp_path / "disk"
    with small_disk(disk, "64m") as resize:
        out = disk / "out"
        assert invoke(main, "preprocess", two_chairs, "--out", out, "--workers", "1", "-q").exit_code == 0
        before = {name: (out / name).read_bytes() for name in _files(out) if not name.startswith(".cache")}
        used = sum(os.path.getsize(os.path.join(r, n)) for r, _, ns in os.walk(disk) for n in ns)
        resize(f"{used // 1024 + 600}k")  # room for the cache, not for a second copy of the shards
        # in a process of its own: HDF5 that hit the full disk used to crash it at exit (status -11)
        args = [str(two_chairs), "--out", str(out), "--workers", "1", "--shard-size-mb", "1", "-q"]
        done = subprocess.run([sys.executable, "-m", "acapkit", "preprocess", *args], capture_output=True,
                              text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})  # fmt: skip
        assert done.returncode == WRITE_FAILED, done.stderr
        assert "No space left on device" in done.stderr and len(done.stderr.strip().splitlines()) == 1
        after = {name: (out / name).read_bytes() for name in _files(out) if not name.startswith(".cache")}
        assert after.keys() == before.keys() and after["manifest.json"] == before["manifest.json"]
        assert shards.open_shards(out).verify() == []


_LIMITED = textwrap.dedent(
    """
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    from acapkit.cli import main
    sys.argv = ["acapkit"] + sys.argv[1:]
    main()
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE and SIGXFSZ")
def test_a_file_size_limit_is_one_line_too(two_chairs, tmp_path):
    script = tmp_path / "limited.py"
    script.write_text(_LIMITED)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    done = subprocess.run([sys.executable, str(script), "preprocess", str(two_chairs), "--out", str(out),
                           "--workers", "1", "-q"], capture_output=True, text=True, env=env)  # fmt: skip
    assert done.returncode == WRITE_FAILED, done.stderr
    assert "Traceback" not in done.stderr and "File too large" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
