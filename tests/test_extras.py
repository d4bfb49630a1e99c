"""The optional extras and the CLI's shared pieces: view, repair, progress, TensorBoard."""

import importlib.util
import io
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import acapkit
from acapkit.cli import main
from acapkit.cli.progress import Progress
from acapkit.datasets import procedural


def test_progress_writes_a_line_per_tenth_off_a_terminal(monkeypatch):
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    bar = Progress(100, label="shapes")
    assert not bar.live
    for _ in range(100):
        bar.advance()
    bar.done()
    lines = stream.getvalue().splitlines()
    assert 10 <= len(lines) <= 12 and "\r" not in stream.getvalue()
    assert lines[-1].startswith("shapes: 100%") and "100/100" in lines[-1]
    quiet = Progress(5, quiet=True)
    quiet.advance(5)
    quiet.done()
    assert stream.getvalue().splitlines() == lines


def test_view_png_of_a_mesh_and_of_a_shard_shape(tmp_path, synchair_shards):
    t = acapkit.template()
    acapkit.save_mesh(str(tmp_path / "part.stl"), t.vertices, t.faces)
    result = CliRunner().invoke(main, ["view", str(tmp_path / "part.stl"), "--png", str(tmp_path / "a.png")])
    assert result.exit_code == 0, result.output
    assert "5402 vertices" in result.output and (tmp_path / "a.png").stat().st_size > 5000
    sid = acapkit.open_shards(synchair_shards).ids[0]
    result = CliRunner().invoke(main, ["view", synchair_shards, sid, "--png", str(tmp_path / "b.png"), "-q"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "b.png").stat().st_size > 5000
    result = CliRunner().invoke(main, ["view", synchair_shards, "--png", str(tmp_path / "c.png")])
    assert result.exit_code == 1 and "needs a SHAPE_ID" in result.output


def test_view_window_without_open3d_or_display_is_one_line(tmp_path):
    t = acapkit.template()
    acapkit.save_mesh(str(tmp_path / "part.obj"), t.vertices, t.faces)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-m", "acapkit", "view", str(tmp_path / "part.obj")], capture_output=True,
                            text=True, env=env)  # fmt: skip
    assert result.returncode == 1
    lines = (result.stdout + result.stderr).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), lines
    assert "acapkit[viz]" in lines[0] or "libusb-1.0-0" in lines[0] or "no display" in lines[0]


def _soup(vertices, faces):
    """Every triangle with its own three corners, as PartNet's OBJs often are."""
    return vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)


REPAIR_CHECK = r"""
import numpy as np
from acapkit.datasets import procedural
from acapkit.geometry.repair import repair

def soup(vertices, faces):
    return vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)

def edges(v, f):
    return np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)

s = soup(*procedural.cylinder())
vertices, faces = repair(*s)
directed = np.sort(np.stack([faces, np.roll(faces, 1, axis=1)], axis=2).reshape(-1, 2), axis=1)
_, counts = np.unique(directed, axis=0, return_counts=True)
assert (counts == 2).all()  # the soup is welded into a closed surface again
assert edges(vertices, faces).max() < 0.3 * edges(*s).max()  # the cylinder's 0.6-long slivers are split
diagonal = np.linalg.norm(np.ptp(s[0], axis=0))
assert np.abs(np.ptp(vertices, axis=0) - np.ptp(s[0], axis=0)).max() < 0.02 * diagonal
print("repair ok")
"""


def _needs(module, extra):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"the [{extra}] extra ({module}) is not installed")


def _python(*args):
    """A fresh interpreter: pymeshlab and open3d bring their own native runtimes, kept out of the test process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=300)


def test_repair_welds_and_remeshes_a_soup():
    _needs("pymeshlab", "remesh")
    result = _python("-c", REPAIR_CHECK)
    assert result.returncode == 0 and "repair ok" in result.stdout, result.stderr[-2000:]


def _soup(vertices, faces):
    """Every triangle with its own three corners, as PartNet's OBJs often are."""
    return vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)


def test_register_takes_repair(tmp_path):
    _needs("pymeshlab", "remesh")
    v, f = _soup(*procedural.capsule())
    acapkit.save_mesh(str(tmp_path / "soup.obj"), v, f)
    out = str(tmp_path / "reg.obj")
    result = _python("-m", "acapkit", "register", str(tmp_path / "soup.obj"), "--repair", "-o", out)
    assert result.returncode == 0, result.stderr[-2000:]
    assert acapkit.load_mesh(out)[0].shape == (5402, 3)


def test_repair_without_pymeshlab_names_the_extra(tmp_path, monkeypatch):
    import acapkit.extras

    real = acapkit.extras.importlib.import_module

    def without_pymeshlab(name):
        if name == "pymeshlab":
            raise ModuleNotFoundError("No module named 'pymeshlab'", name="pymeshlab")
        return real(name)

    monkeypatch.setattr(acapkit.extras.importlib, "import_module", without_pymeshlab)
    t = acapkit.template()
    acapkit.save_mesh(str(tmp_path / "p.obj"), t.vertices, t.faces)
    result = CliRunner().invoke(main, ["register", str(tmp_path / "p.obj"), "--repair", "-o", str(tmp_path / "r.obj")])
    assert result.exit_code == 1
    assert "--repair needs pymeshlab: pip install 'acapkit[remesh]'" in result.output
    result = CliRunner().invoke(main, ["preprocess", str(tmp_path), "--out", str(tmp_path / "s"), "--repair"])
    assert result.exit_code == 1 and "acapkit[remesh]" in result.output


def test_training_writes_tensorboard_events(synchair_shards, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("tensorboard", reason="the [tensorboard] extra is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    import dsgnet
    from dsgnet.model import Config

    config = Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4))
    options = dsgnet.TrainOptions(steps=2, batch_size=4, eval_every=2, checkpoint_every=2, vertex_parts=8)
    dsgnet.TrainRun(synchair_shards, tmp_path / "run", options, config, log=lambda *_: None).train()
    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    scalars = events.Tags()["scalars"]
    for tag in ("loss/loss", "loss/vertex", "loss/geometry", "eval/vertex_rms", "train/lr"):
        assert tag in scalars, scalars
    assert [s.step for s in events.Scalars("loss/loss")] == [1, 2]
    images = events.Images("eval/reconstruction")
    assert [i.step for i in images] == [1, 2] and images[0].width == 480
    assert os.path.exists(tmp_path / "run" / "metrics.jsonl")


VIEW_CHECK = r"""
import os
import numpy as np
import acapkit
from acapkit.extras import require
try:
    o3d = require("open3d", "viz", "acapkit view")
except acapkit.MissingExtra as exc:
    print("SKIP", exc)
    raise SystemExit(0)
from acapkit.render.window import show
shown = []
o3d.visualization.draw_geometries = lambda geometries, **kw: shown.append((geometries, kw))
os.environ["DISPLAY"] = ":0"
t = acapkit.template()
show([(t.vertices, t.faces), (t.vertices + 1, t.faces)], [[1, 0, 0], [0, 1, 0]], title="two boxes")
(geometries, options), = shown
assert [len(g.vertices) for g in geometries] == [5402, 5402] and options["window_name"] == "two boxes"
assert np.allclose(np.asarray(geometries[1].vertex_colors)[0], [0, 1, 0]) and geometries[0].has_vertex_normals()
print("view ok")
"""


def test_view_builds_open3d_meshes_for_the_window():
    _needs("open3d", "viz")
    result = _python("-c", VIEW_CHECK)
    assert result.returncode == 0, result.stderr[-2000:]
    if result.stdout.startswith("SKIP"):
        pytest.skip(result.stdout.strip()[5:])
    assert "view ok" in result.stdout


def test_preprocess_takes_repair(tmp_path):
    _needs("pymeshlab", "remesh")
    from partnet_shapes import write_chair

    write_chair(str(tmp_path / "in" / "chair"))
    result = _python("-m", "acapkit", "preprocess", str(tmp_path / "in"), "--out", str(tmp_path / "s"), "--repair",
                     "--workers", "1", "-q")  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    ds = acapkit.open_shards(str(tmp_path / "s"))
    assert len(ds) == 1 and ds.get(ds.ids[0]).n_parts == 6  # its six leaves
    assert ds.manifest["stage_params"]["repair"] is True  # and it is part of the cache keys
