"""The package face: the public verbs at the top, types, layers, python -m, extras' messages."""

import ast
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import acapkit
from acapkit.cli import main
from acapkit.extras import MissingExtra, require
from conftest import fixture_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_name_in_all_exists_and_is_sorted():
    assert acapkit.__all__ == sorted(acapkit.__all__)
    for name in acapkit.__all__:
        assert hasattr(acapkit, name), name
    assert os.path.exists(os.path.join(ROOT, "acapkit", "py.typed"))
    assert acapkit.__version__ and acapkit.__version__ != "0+unknown"


def test_import_needs_no_torch():
    code = "import sys, acapkit; acapkit.encode(acapkit.template().vertices); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


#: Each room's rank (docs/design.md, "Layers"): a module imports only from rooms of a lower rank
#: or from its own room. Rooms are a package's first two levels ("acapkit.geometry").
RANKS = {
    "acapkit.errors": 0, "acapkit.typed": 0, "acapkit.version": 0, "acapkit.extras": 1,
    "acapkit.io": 2, "acapkit.geometry": 3,
    "acapkit.registration": 4, "acapkit.parts": 4, "acapkit.metrics": 4, "acapkit.render": 4,
    "acapkit.shards": 5, "acapkit.datasets": 5,
    "acapkit.api": 6, "acapkit.demo": 6, "acapkit.cli": 7, "acapkit": 8, "acapkit.__main__": 9,
    "pipelines.cache": 10, "pipelines.executors": 10, "pipelines.splits": 10,
    "pipelines.stages": 11, "pipelines.preprocess": 12,
    "pipelines.quickstart": 13, "pipelines.cli": 14, "pipelines": 15, "pipelines.__main__": 15,
    "dsgnet.nn": 20, "dsgnet.data": 20, "dsgnet.losses": 21, "dsgnet.model": 22, "dsgnet.recursive": 23,
    "dsgnet.train": 23, "dsgnet.runs": 24, "dsgnet.apps": 25, "dsgnet.evaluate": 26, "dsgnet.api": 26,
    "dsgnet.demo": 27, "dsgnet.cli": 28, "dsgnet": 29, "dsgnet.__main__": 30,
}


def _modules():
    """{dotted module name: path} of the three packages."""
    found = {}
    for top in ("acapkit", "pipelines", "dsgnet"):
        for folder, _, files in os.walk(os.path.join(ROOT, top)):
            for name in files:
                if name.endswith(".py"):
                    path = os.path.join(folder, name)
                    dotted = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    found[dotted.removesuffix(".__init__")] = path
    return found


def _imports(path, modules, top_level_only=False):
    """The project modules a file imports (``from a import b``: a.b where it is a module, else a)."""
    tree = ast.parse(open(path).read())
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names if alias.name in modules)
        elif isinstance(node, ast.ImportFrom) and node.module in modules:
            for alias in node.names:
                yield f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in modules else node.module


def _room(module):
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else parts[0]


def test_layers_point_down():
    """No import, at the top or inside a function, points to a room of a higher rank."""
    modules = _modules()
    assert {_room(m) for m in modules} <= set(RANKS), {_room(m) for m in modules} - set(RANKS)
    for module, path in modules.items():
        for target in set(_imports(path, modules)):
            if _room(target) != _room(module):
                assert RANKS[_room(target)] < RANKS[_room(module)], (module, target)
    assert "acapkit.geometry.template" not in set(_imports(modules["acapkit.geometry.acap"], modules))


def test_no_import_circles():
    modules = _modules()
    graph = {m: set(_imports(p, modules, top_level_only=True)) - {m} for m, p in modules.items()}
    state = {}

    def visit(module, path):
        state[module] = "open"
        for target in graph[module]:
            assert state.get(target) != "open", " -> ".join(path + [target])
            if target not in state:
                visit(target, path + [target])
        state[module] = "done"

    for module in graph:
        if module not in state:
            visit(module, [module])


def test_no_module_over_700_lines():
    long = {m: n for m, p in _modules().items() if (n := sum(1 for _ in open(p))) > 700}
    assert not long, long


def test_encode_decode_round_trip_at_the_top():
    t = acapkit.template()
    assert t.vertices.shape == (5402, 3) and t.faces.shape == (10800, 3)
    rotation = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    rotation *= np.sign(np.linalg.det(rotation))
    deformed = 1.7 * t.vertices @ rotation.T + [0.3, -0.2, 1.0]
    features = acapkit.encode(deformed)
    assert features.shape == (5402, 9)
    back = acapkit.decode(features, center=deformed.mean(axis=0))
    assert np.abs(back - deformed).max() < 1e-9  # similarity transforms are exact
    batch = acapkit.decode(np.stack([features, features]))
    assert batch.shape == (2, 5402, 3)


def test_stl_is_welded_and_encodes_in_the_reference_order(tmp_path):
    t = acapkit.template()
    deformed = t.vertices * [1.0, 1.5, 0.8]
    path = str(tmp_path / "part.stl")
    acapkit.save_mesh(path, deformed, t.faces)
    vertices, faces = acapkit.load_mesh(path)
    assert vertices.shape == (5402, 3)  # 32,400 corners before welding
    features = acapkit.encode(vertices, faces=faces)
    assert np.abs(features - acapkit.encode(deformed)).max() < 1e-5  # STL stores float32
    with pytest.raises(acapkit.InputError, match="faces"):
        acapkit.encode(vertices, faces=faces[::-1])
    # the command line too
    runner = CliRunner()
    result = runner.invoke(main, ["encode", path, "-o", str(tmp_path / "f.npy"), "-q"])
    assert result.exit_code == 0, result.output
    assert np.abs(np.load(tmp_path / "f.npy") - features).max() < 1e-12


@pytest.mark.parametrize("ext", ["obj", "ply", "glb", "off"])
def test_save_mesh_by_extension_and_decode_writes_it(tmp_path, ext):
    t = acapkit.template()
    path = str(tmp_path / f"box.{ext}")
    acapkit.save_mesh(path, t.vertices, t.faces, colors=[0.2, 0.4, 0.6])
    vertices, faces = acapkit.load_mesh(path)
    assert np.abs(vertices - t.vertices).max() < 1e-6 and np.array_equal(faces, t.faces)
    np.save(tmp_path / "f.npy", acapkit.encode(t.vertices * 2))
    out = str(tmp_path / f"decoded.{ext}")
    result = CliRunner().invoke(main, ["decode", str(tmp_path / "f.npy"), "-o", out, "-q"])
    assert result.exit_code == 0, result.output
    assert acapkit.load_mesh(out)[0].shape == (5402, 3)


def test_decode_names_an_unknown_extension(tmp_path):
    np.save(tmp_path / "f.npy", acapkit.encode(acapkit.template().vertices))
    result = CliRunner().invoke(main, ["decode", str(tmp_path / "f.npy"), "-o", str(tmp_path / "x.xyz")])
    assert result.exit_code == 1
    assert "unknown mesh format 'xyz'" in result.output


def test_obb_register_tree_and_metrics_at_the_top():
    t = acapkit.template()
    part = t.vertices * [0.2, 1.0, 0.3] + [0.5, 0.0, 0.0]
    box = acapkit.fit_obb(part)
    assert np.allclose(np.sort(box.size), [0.1, 0.15, 0.5], atol=1e-6)
    options = acapkit.RegistrationOptions(levels=((15, 6, 2.0, 0.1), (30, 2, 0.3, 0.1)))
    reg = acapkit.register(part, t.faces, options=options)
    assert reg.vertices.shape == (5402, 3) and reg.report["chamfer_mean"] < 1e-2
    tree = acapkit.read_tree(fixture_path("structurenet_chair.json"))
    assert tree.root.children
    a = np.random.default_rng(0).normal(size=(64, 3))
    assert acapkit.chamfer(a, a) == 0.0 and acapkit.emd(a, a) == 0.0
    assert acapkit.sample_shape([(t.vertices, t.faces)], 100).shape == (100, 3)


def test_python_m_runs_the_command_lines():
    out = subprocess.run([sys.executable, "-m", "acapkit", "--help"], capture_output=True, text=True, check=True)
    for command in ("encode", "register", "view", "preprocess", "demo"):
        assert f"  {command} " in out.stdout, command
    out = subprocess.run([sys.executable, "-m", "pipelines", "--help"], capture_output=True, text=True, check=True)
    assert "preprocess" in out.stdout and "demo" in out.stdout


def test_missing_extra_is_one_line_naming_it(monkeypatch):
    with pytest.raises(MissingExtra, match=r"needs not_a_module_here: pip install 'acapkit\[viz\]'"):
        require("not_a_module_here", "viz", "acapkit view")

    def broken(name):
        raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")

    monkeypatch.setattr("importlib.import_module", broken)
    with pytest.raises(MissingExtra, match="libusb-1.0.*apt-get install libusb-1.0-0"):
        require("open3d", "viz", "acapkit view")
