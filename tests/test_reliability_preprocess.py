"""Issue 15: preprocess deletes only what it made, trusts no stale set, leaves no orphans."""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from test_preprocess import FAST, template_chair
from test_reliability_cli import error_line, invoke

from acapkit import shards
from acapkit.cli import main
from acapkit.errors import InputError
from pipelines import preprocess as pp


@pytest.fixture(scope="module")
def one_chair(tmp_path_factory):
    root = tmp_path_factory.mktemp("one")
    template_chair(str(root / "chair_a"))
    return root


def test_no_resume_with_a_missing_input_keeps_the_cache(one_chair, tmp_path):
    out = tmp_path / "out"
    pp.preprocess(str(one_chair), str(out), FAST, workers=1)
    assert (out / pp.CACHE_DIR).is_dir()
    line = error_line(invoke(main, "preprocess", tmp_path / "nothing", "--out", out, "--no-resume", "-q"))
    assert "nothing: no such folder" in line
    assert (out / pp.CACHE_DIR / "shapes").is_dir()  # dropped before anything else, until now


def test_an_output_folder_with_foreign_files_is_refused_untouched(one_chair, tmp_path):
    out = tmp_path / "mine"
    (out / ".cache").mkdir(parents=True)
    (out / ".cache" / "thesis.tex").write_text("years of work")
    (out / "summary.json").write_text('{"my": "summary"}')
    (out / "notes.txt").write_text("mine")
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    result = invoke(main, "preprocess", one_chair, "--out", out, "--no-resume", "-q")
    line = error_line(result)
    assert f"Error: {out}: holds files acapkit preprocess did not write (notes.txt)" in line
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    assert (out / "summary.json").read_text() == '{"my": "summary"}'


def test_a_user_manifest_is_foreign_too(one_chair, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text('{"mine": true}')
    with pytest.raises(InputError, match=r"did not write \(manifest.json\)"):
        pp.preprocess(str(one_chair), str(out), FAST, workers=1)
    assert (out / "manifest.json").read_text() == '{"mine": true}'


def test_an_output_of_an_earlier_version_is_taken_and_marked(one_chair, tmp_path):
    out = tmp_path / "out"
    pp.preprocess(str(one_chair), str(out), FAST, workers=1)
    os.remove(out / pp.MARKER)  # as runs before the marker left it
    summary = pp.preprocess(str(one_chair), str(out), FAST, workers=1, resume=False)
    assert summary["shapes_written"] == 1 and summary["shapes_computed"] == 1 and (out / pp.MARKER).is_file()


def test_a_rerun_that_rejects_every_shape_leaves_no_set_to_trust(one_chair, tmp_path):
    out = tmp_path / "out"
    assert invoke(main, "preprocess", one_chair, "--out", out, "--workers", "1", "-q").exit_code == 0
    assert shards.open_shards(out).ids == ["chair_a"]
    bad = tmp_path / "bad" / "chair_a"
    bad.mkdir(parents=True)
    (bad / "result_after_merging.json").write_text("[{not json")
    line = error_line(invoke(main, "preprocess", bad.parent, "--out", out, "--workers", "1", "-q"))
    assert "no shape was accepted" in line and "the previous run's shard set was removed" in line
    assert not (out / "manifest.json").exists() and not list(out.glob("shard-*.h5"))
    assert (out / pp.CACHE_DIR).is_dir()  # the finished work is still cached
    assert "no manifest.json" in error_line(invoke(main, "inspect", out))


def test_workers_below_one_are_refused_before_anything_is_made(one_chair, tmp_path):
    out = tmp_path / "out"
    result = invoke(main, "preprocess", one_chair, "--out", out, "--workers", "-1")
    assert result.exit_code == 2 and "-1 is not in the range x>=1" in result.output and not out.exists()
    with pytest.raises(InputError, match="--workers: must be at least 1, got 0"):
        pp.preprocess(str(one_chair), str(out), FAST, workers=0)


_ORPHANS = textwrap.dedent(
    """
    import os, sys, time
    from pipelines import executors

    def work(item):
        os.write(1, f"worker {os.getpid()}\\n".encode())  # one write: two workers' lines cannot interleave
        time.sleep(120)
        return item

    executors.run_local(work, [1, 2], lambda r: None, lambda item, exc: None, workers=2)
    """
)


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_when_their_parent_is_killed(tmp_path):
    script = tmp_path / "orphans.py"
    script.write_text(_ORPHANS)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    workers, other = [], []
    try:
        while len(workers) < 2:
            line = parent.stdout.readline()
            assert line, f"the parent ended before its workers started (it printed {other})"
            found = re.findall(r"worker (\d+)", line)
            workers += [int(pid) for pid in found]
            if not found:  # anything else a library prints on the way
                other.append(line.strip())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 5
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_alive, workers)), "workers outlived their parent"
    finally:
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_summary_says_when_a_previous_set_was_removed(one_chair, tmp_path):
    out = tmp_path / "out"
    summary = pp.preprocess(str(one_chair), str(out), FAST, workers=1)
    assert summary["removed_previous_set"] is False
    assert json.loads((out / "summary.json").read_text())["removed_previous_set"] is False
