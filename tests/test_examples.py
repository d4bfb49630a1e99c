"""Every example runs on its small default, writes only into the folder it is given, and is listed."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = sorted(f for f in os.listdir(os.path.join(ROOT, "examples")) if f.endswith(".py"))
NEEDS_TORCH = {"synchair_to_dataloader.py", "mix_from_python.py"}


def test_there_are_examples_and_the_readme_lists_each():
    assert len(EXAMPLES) >= 3
    readme = open(os.path.join(ROOT, "README.md")).read()
    for name in EXAMPLES:
        assert f"examples/{name}" in readme, name


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs_and_writes_its_picture(name, tmp_path):
    if name in NEEDS_TORCH:
        pytest.importorskip("torch")
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, os.path.join(ROOT, "examples", name), "--out", str(out)],
                            cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    picture = out / name.replace(".py", ".png")
    assert picture.exists() and picture.stat().st_size > 10_000, result.stdout
    assert sorted(os.listdir(tmp_path)) == ["out"]  # nothing written outside --out
    assert "wrote" in result.stdout
