import dataclasses
import errno
import json
import os
import shutil

import numpy as np
import pytest
from partnet_shapes import write_chair
from test_reliability_cli import invoke

from acapkit import shards
from acapkit.cli import main
from acapkit.geometry import acap
from acapkit.geometry.template import get_template
from pipelines import cli as preprocess_cli
from pipelines import preprocess as pp
from pipelines.cli import WRITE_FAILED
from pipelines.stages import Params, load_record, process_shape

T = get_template()
FAST = Params(registration={"report_samples": 2000, "samples": 8000}, relation_samples=512)


def template_chair(folder, bend=0.0):
    """A PartNet chair whose leaf OBJs have the template's topology (as SynChair's)."""
    from acapkit.geometry import deformations as deform
    from acapkit.geometry.boxes import Box
    from acapkit.io import meshes as meshio

    write_chair(folder)
    hierarchy = json.load(open(os.path.join(folder, "result_after_merging.json")))
    boxes = {
        "new-3": ((0.0, 0.75, -0.225), (0.5, 0.6, 0.05)),
        "new-6": ((0.0, 0.425, 0.125), (0.5, 0.05, 0.25)),
        "new-7": ((0.0, 0.425, -0.125), (0.5, 0.05, 0.25)),
    }
    for k, c in enumerate([(0.2, 0.2, 0.2), (-0.2, 0.2, 0.2), (-0.2, 0.2, -0.2), (0.2, 0.2, -0.2)]):
        boxes[f"new-{10 + k}"] = (c, (0.05, 0.4, 0.05))
    for name, (center, size) in boxes.items():
        v = Box(np.array(center), np.array(size), np.eye(3)).place_template(T.vertices)
        if bend:
            v = deform.bend(v, bend, axis=1, toward=2)
        meshio.save_obj(os.path.join(folder, "objs", f"{name}.obj"), v, T.faces)
    return hierarchy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("input")
    template_chair(str(root / "chair_a"))
    template_chair(str(root / "chair_b"), bend=0.2)
    write_chair(str(root / "chair_boxes"))  # 12-triangle boxes: registration runs
    bad = root / "broken"
    bad.mkdir()
    (bad / "result_after_merging.json").write_text("[{not json")
    return root


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    summary = pp.preprocess(str(dataset), str(out), FAST, workers=2)
    return out, summary


def test_preprocess_writes_shards_and_reports_rejections(run):
    out, summary = run
    assert summary["shapes_in"] == 4 and summary["shapes_written"] == 3
    assert summary["shapes_rejected"] == {"unreadable": 1}
    # the seat leaf is two OBJ files: their union is no longer template topology
    assert summary["parts_template_topology"] == 10 and summary["parts_registered"] == 8
    rejections = [json.loads(line) for line in open(out / "rejections.jsonl")]
    assert rejections[0]["shape_id"] == "broken" and "malformed JSON" in rejections[0]["reason"]
    ds = shards.open_shards(str(out))
    assert sorted(ds.ids) == ["chair_a", "chair_b", "chair_boxes"]
    rec = ds.get("chair_a")
    assert rec.features.shape == (6, 5402, 9) and len(rec.labels) == 6
    assert "chair/chair_base/regular_leg_base/leg" in rec.labels
    # template-topology parts were taken as registered: decode gives them back
    decoded = acap.decode(rec.features.astype(np.float64), center=rec.centers)
    assert np.abs(decoded - rec.vertices).max() < 3e-3  # ACAP of boxes scaled unevenly: not exact
    # the summary's round trip is of the written features, every part's (the registered
    # seat's sharp box edges: 2.7e-2 of its diagonal)
    assert summary["acap_roundtrip"]["max"] > 1e-2
    # relations were detected: the four legs are symmetric, the base touches the seat
    base = rec.tree["children"][2]["children"][0]
    assert {e["type"] for e in base["edges"]} >= {"REF_SYM"}


def test_the_exact_encoding_writes_features_that_decode_back(dataset, tmp_path):
    params = dataclasses.replace(FAST, acap_encoding="exact")
    outcome = process_shape(str(dataset / "chair_b"), params, str(tmp_path / "cache"))
    trips = [r["acap_roundtrip_max"] for r in outcome["registration"]]
    # the authors' fits: bent, unevenly scaled boxes 4e-4 to 6e-4, the registered seat 2.7e-2
    assert outcome["status"] == "ok" and max(trips) < 1e-9, trips
    arrays, _ = load_record(str(tmp_path / "cache"), outcome["key"])
    decoded = acap.decode(arrays["features"], center=arrays["centers"])
    assert np.abs(decoded - arrays["vertices"]).max() < 1e-9
    with pytest.raises(ValueError, match="acap_encoding"):
        Params(acap_encoding="smooth")


def test_rerun_reuses_the_cache_and_is_byte_identical(dataset, run):
    out, _ = run
    before = {n: open(out / n, "rb").read() for n in os.listdir(out) if n.endswith(".h5")}
    summary = pp.preprocess(str(dataset), str(out), FAST, workers=1)
    assert summary["shapes_computed"] == 0 and summary["shapes_from_cache"] == 4
    after = {n: open(out / n, "rb").read() for n in os.listdir(out) if n.endswith(".h5")}
    assert before == after and before


def test_a_half_finished_run_resumes(dataset, tmp_path):
    # finish one shape by hand (as a killed run would have), then run everything
    out = tmp_path / "out"
    cache = out / pp.CACHE_DIR
    first = process_shape(str(dataset / "chair_a"), FAST, str(cache))
    assert first["status"] == "ok" and not first["cached"]
    summary = pp.preprocess(str(dataset), str(out), FAST, workers=1)
    assert summary["shapes_from_cache"] == 1 and summary["shapes_written"] == 3


def test_changing_an_input_recomputes_only_that_shape(dataset, tmp_path):
    root = tmp_path / "in"
    shutil.copytree(dataset, root)
    out = tmp_path / "out"
    pp.preprocess(str(root), str(out), FAST, workers=1)
    with open(root / "chair_a" / "objs" / "new-3.obj", "a") as fh:
        fh.write("\n# edited\n")
    summary = pp.preprocess(str(root), str(out), FAST, workers=1)
    assert summary["shapes_computed"] == 1


def test_cli_preprocess_and_bad_output(dataset, tmp_path):
    out = tmp_path / "cli"
    result = invoke(main, "preprocess", str(dataset), "--out", str(out), "--workers", "1", "--quiet")
    assert result.exit_code == 0, result.output
    assert (out / "manifest.json").exists() and result.output == ""
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    result = invoke(main, "preprocess", str(dataset), "--out", str(blocked / "x"))
    assert result.exit_code == 1 and "Traceback" not in result.output
    result = invoke(main, "preprocess", str(tmp_path / "nothing"), "--out", str(out))
    assert result.exit_code == 1 and "no such folder" in result.output


def test_dask_executor_gives_the_same_shards(dataset, run, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _ = run
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            summary = pp.preprocess(str(dataset), str(tmp_path / "dask"), FAST, executor="dask", scheduler=client)
    assert summary["shapes_written"] == 3
    mine = shards.open_shards(str(tmp_path / "dask"))
    theirs = shards.open_shards(str(out))
    for shape_id in theirs.ids:
        assert np.array_equal(mine.get(shape_id).features, theirs.get(shape_id).features)


def test_kill_minus_9_midway_then_resume_gives_the_same_shards(dataset, run, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    script = (
        "import sys; from pipelines.preprocess import preprocess; from pipelines.stages import Params; "
        f"preprocess(sys.argv[1], sys.argv[2], Params(**{FAST.__dict__!r}), workers=1)"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(dataset), str(out)], start_new_session=True)
    shapes_dir = out / pp.CACHE_DIR / "shapes"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:  # wait until some shape is finished
        if shapes_dir.exists() and any(p.suffix == ".json" for p in shapes_dir.rglob("*")):
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()  # killed before the shards were written
    summary = pp.preprocess(str(dataset), str(out), FAST, workers=1)
    assert summary["shapes_from_cache"] >= 1 and summary["shapes_written"] == 3
    reference, _ = run
    for name in os.listdir(reference):
        if name.endswith(".h5"):
            assert (out / name).read_bytes() == (reference / name).read_bytes()


def _files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _disk_full_for(monkeypatch, wanted):
    """Make every atomic write whose target ``wanted(path)`` accepts fail as a full disk does."""
    real = shards.writer.write_atomic

    def write_atomic(path, write, mode="w"):
        if not wanted(os.fspath(path)):
            return real(path, write, mode)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), f"{path}.tmp.{os.getpid()}")

    monkeypatch.setattr(shards.writer, "write_atomic", write_atomic)


@pytest.fixture
def fast_cli(monkeypatch):
    """`acapkit preprocess` with the parameters of the ``run`` fixture (its cache applies)."""
    monkeypatch.setattr(preprocess_cli, "Params", lambda **fields: dataclasses.replace(FAST, **fields))


def test_a_full_disk_while_caching_stops_the_run_keeps_everything_and_resumes(dataset, run, tmp_path, monkeypatch,
                                                                                fast_cli):  # fmt: skip
    reference, _ = run
    root, out = tmp_path / "in", tmp_path / "out"
    shutil.copytree(dataset, root)
    shutil.copytree(reference, out)  # a finished set and its cache
    with open(root / "chair_a" / "objs" / "new-3.obj", "a") as fh:
        fh.write("# the same mesh under a new cache key: chair_a is computed again\n")
    before = _files(out)
    with monkeypatch.context() as patch:
        _disk_full_for(patch, lambda path: True)
        # two workers: the error crosses the process pool, which then stops
        result = invoke(main, "preprocess", str(root), "--out", str(out), "--workers", "2", "-q")
    assert result.exit_code == WRITE_FAILED, result.output
    (line,) = result.output.strip().splitlines()  # one line: the path, the reason, what to do
    assert line.startswith(f"Error: {out / pp.CACHE_DIR / 'shapes'}")
    assert "cannot write (No space left on device); finished work is kept" in line and "--resume" in line
    assert _files(out) == before  # shards, manifest and cached results as they were, no stray files
    result = invoke(main, "preprocess", str(root), "--out", str(out), "--workers", "1", "--resume", "-q")
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["shapes_computed"] == 1 and summary["shapes_from_cache"] == 3
    assert {n: b for n, b in _files(out).items() if n.endswith(".h5")} == {
        n: b for n, b in _files(reference).items() if n.endswith(".h5")
    }


def test_a_full_disk_while_writing_shards_keeps_the_previous_set(dataset, run, tmp_path, monkeypatch, fast_cli):
    reference, _ = run
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    before = _files(out)
    # every shape's parts exceed 0.5 MiB: one shape per shard, files the old manifest does not list
    args = ["preprocess", str(dataset), "--out", str(out), "--workers", "1", "-q", "--shard-size-mb", "0.5"]
    with monkeypatch.context() as patch:
        _disk_full_for(patch, lambda path: path.endswith("manifest.json"))  # after the shards were renamed in
        result = invoke(main, *args)
    assert result.exit_code == WRITE_FAILED, result.output
    (line,) = result.output.strip().splitlines()
    assert line.startswith(f"Error: {out}: cannot write shards (No space left on device)")
    assert "the folder keeps what it held before" in line
    assert _files(out) == before
    assert shards.open_shards(out).verify() == []
    result = invoke(main, *args)
    assert result.exit_code == 0, result.output
    ds, ref = shards.open_shards(out), shards.open_shards(reference)
    assert len(ds.manifest["shards"]) == 3 and ds.verify() == []
    for shape_id in ref.ids:
        assert np.array_equal(ds.get(shape_id).features, ref.get(shape_id).features)
