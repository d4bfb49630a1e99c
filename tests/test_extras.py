"""The optional extras and the CLI's shared pieces: view, repair, progress, TensorBoard."""

import io
import os

import numpy as np
import pytest
from click.testing import CliRunner

import acapkit
import acapkit.extras
from acapkit import procedural
from acapkit.cli import main
from acapkit.cli.progress import Progress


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


def test_view_window_without_open3d_or_display_is_one_line(tmp_path, monkeypatch):
    t = acapkit.template()
    acapkit.save_mesh(str(tmp_path / "part.obj"), t.vertices, t.faces)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = CliRunner().invoke(main, ["view", str(tmp_path / "part.obj")])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ")
    assert "acapkit[viz]" in lines[0] or "libusb-1.0-0" in lines[0] or "no display" in lines[0]


def _soup(vertices, faces):
    """Every triangle with its own three corners, as PartNet's OBJs often are."""
    return vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)


def test_repair_welds_and_remeshes_a_soup():
    pytest.importorskip("pymeshlab", reason="the [remesh] extra (pymeshlab) is not installed")
    from acapkit.repair import repair

    soup = _soup(*procedural.cylinder())
    vertices, faces = repair(*soup)
    def edges(v, f):
        return np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)

    diagonal = np.linalg.norm(np.ptp(soup[0], axis=0))
    directed = np.sort(np.stack([faces, np.roll(faces, 1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    _, counts = np.unique(directed, axis=0, return_counts=True)
    assert (counts == 2).all()  # the soup is welded into a closed surface again
    assert edges(vertices, faces).max() < 0.3 * edges(*soup).max()  # the cylinder's 0.6-long slivers are split
    assert np.abs(np.ptp(vertices, axis=0) - np.ptp(soup[0], axis=0)).max() < 0.02 * diagonal


def test_register_and_preprocess_take_repair(tmp_path):
    pytest.importorskip("pymeshlab", reason="the [remesh] extra (pymeshlab) is not installed")
    v, f = _soup(*procedural.capsule())
    acapkit.save_mesh(str(tmp_path / "soup.obj"), v, f)
    result = CliRunner().invoke(main, ["register", str(tmp_path / "soup.obj"), "--repair", "-o",
                                       str(tmp_path / "reg.obj")])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert acapkit.load_mesh(str(tmp_path / "reg.obj"))[0].shape == (5402, 3)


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


def test_view_builds_open3d_meshes_for_the_window(monkeypatch):
    try:
        o3d = acapkit.extras.require("open3d", "viz", "acapkit view")
    except acapkit.MissingExtra as exc:
        pytest.skip(str(exc))
    from acapkit.view import show

    shown = []
    monkeypatch.setattr(o3d.visualization, "draw_geometries", lambda geometries, **kw: shown.append((geometries, kw)))
    monkeypatch.setenv("DISPLAY", ":0")
    t = acapkit.template()
    show([(t.vertices, t.faces), (t.vertices + 1, t.faces)], [[1, 0, 0], [0, 1, 0]], title="two boxes")
    (geometries, options), = shown
    assert [len(g.vertices) for g in geometries] == [5402, 5402] and options["window_name"] == "two boxes"
    assert np.allclose(np.asarray(geometries[1].vertex_colors)[0], [0, 1, 0]) and geometries[0].has_vertex_normals()
