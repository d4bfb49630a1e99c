"""Benchmark results as JSON (benchmarks/results.py) and the table built from them (benchmarks/make_table.py)."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    """A script of benchmarks/ as a module (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


results = _load("results")
make_table = _load("make_table")


def _result(name, figures, date="2026-12-25T12:00:00+00:00", cpu="Test CPU"):
    machine = {"cpu": cpu, "cores": 2, "memory_gib": 8.0, "os": "Linux", "python": "3.11", "libraries": {},
               "load_average_start": [1.0, 1.0, 1.0], "load_average_end": [2.5, 1.0, 1.0], "gpu": False}  # fmt: skip
    return {"name": name, "description": f"what {name} measures", "command": f"python benchmarks/bench_{name}.py",
            "argv": [], "date": date, "commit": {"sha": "0123456789abcdef", "dirty": False}, "machine": machine,
            "figures": figures}  # fmt: skip


def test_figure_orients_ratio_and_target():
    fast = results.figure("decode", 0.5, "ms", baseline=2.0, baseline_name="before", target=0.7)
    assert fast["ratio"] == pytest.approx(4.0) and fast["met"] is True
    assert fast["baseline"] == {"name": "before", "value": 2.0}
    rate = results.figure("read", 100.0, "parts/s", baseline=400.0, baseline_name=".npy", target=200.0, better="higher")
    assert rate["ratio"] == pytest.approx(0.25) and rate["met"] is False
    check = results.figure("same as brute force", True, "", target=True, better=None)
    assert check["ratio"] is None and check["met"] is True
    bare = results.figure("build", 3.0, "s")
    assert bare["baseline"] is None and bare["ratio"] is None and bare["target"] is None and bare["met"] is None


def test_table_rows_from_two_results(tmp_path):
    encode = results.figure("encode one part", 9.0, "ms", baseline=900.0, baseline_name="per-vertex loop", target=20.0)
    share = results.figure("registration share", 80.0, "%", target=90.0, better="higher")
    (tmp_path / "geometry.json").write_text(json.dumps(_result("geometry", [encode])))
    (tmp_path / "synchair.json").write_text(json.dumps(_result("synchair", [share], "2026-12-24T08:00:00+00:00",
                                                                 cpu="Other CPU")))  # fmt: skip
    loaded = make_table.load_results(tmp_path)
    assert [r["name"] for r in loaded] == ["geometry", "synchair"]
    rows = make_table.table_rows(loaded)
    assert rows == [
        ["geometry", "encode one part", "9 ms", "900 ms (per-vertex loop)", "100", "<= 20 ms", "yes",
         "M1, load 1.0-2.5"],
        ["synchair", "registration share", "80 %", "", "", ">= 90 %", "**no**", "M2, load 1.0-2.5"],
    ]  # fmt: skip
    page = make_table.render(loaded)
    assert page.count("| geometry |") == 1 and page.count("| synchair |") == 1
    assert "`python benchmarks/bench_geometry.py`" in page and "Test CPU" in page and "Other CPU" in page
    assert "what synchair measures" in page


def test_write_result_is_read_by_the_table(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["benchmarks/bench_demo.py", "--n", "3"])
    rows = [results.figure("demo", 1.5, "s", baseline=3.0, baseline_name="naive")]
    assert results.write_result("demo", rows, tmp_path / "out", enabled=False) is None
    path = results.write_result("demo", rows, tmp_path / "out", gpu=False, description="A demo.")
    assert path == tmp_path / "out" / "demo.json"
    written = json.loads(path.read_text())
    assert written["command"] == "python benchmarks/bench_demo.py --n 3"
    assert written["machine"]["cores"] >= 1 and written["machine"]["gpu"] is False
    assert len(written["machine"]["load_average_start"]) == 3 and "numpy" in written["machine"]["libraries"]
    assert written["date"].endswith("+00:00")
    (row,) = make_table.table_rows(make_table.load_results(tmp_path / "out"))
    assert row[:6] == ["demo", "demo", "1.5 s", "3 s (naive)", "2", ""]


def test_description_is_the_first_paragraph():
    assert results.description_of("\nFirst line,\nsecond line.\n\nRun: more.\n") == "First line, second line."
