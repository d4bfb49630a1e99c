import json

import numpy as np
from test_reliability_cli import invoke

from acapkit.cli import main
from acapkit.demo import demo_part
from acapkit.geometry import acap
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from conftest import fixture_path

T = get_template()


def run(*args):
    return invoke(main, *args)  # fails the test when an exception escapes


def test_template_obb_encode_decode_chain(tmp_path):
    box = tmp_path / "box.obj"
    assert run("template", "-o", box).exit_code == 0
    v, f = meshio.load_mesh(box)
    assert np.abs(v - T.vertices).max() < 1e-9 and np.array_equal(f, T.faces)

    part = tmp_path / "part.obj"
    meshio.save_obj(part, demo_part(), T.faces)
    out = run("obb", part, "--quiet")
    numbers = np.array(out.output.split(), dtype=float)
    assert out.exit_code == 0 and numbers.shape == (12,)
    data = json.loads(run("obb", part, "--json").output)
    assert np.allclose(data["box"], numbers) and np.isclose(data["volume"], np.prod(data["size"]))

    feats = tmp_path / "f.npy"
    assert run("encode", part, "-o", feats, "-q").exit_code == 0
    f = np.load(feats)
    assert f.shape == (5402, 9) and f.dtype == np.float64
    bounded = acap.encode(demo_part(), T, encoding="bounded")  # what preprocess writes
    assert np.abs(f - bounded).max() < 1e-6  # OBJ keeps 9 digits

    decoded = tmp_path / "d.obj"
    center = demo_part().mean(axis=0)
    assert run("decode", feats, "-o", decoded, "--center", *center).exit_code == 0
    d, _ = meshio.load_mesh(decoded)
    assert np.linalg.norm(d - demo_part(), axis=1).max() < 2e-3 * np.linalg.norm(np.ptp(d, axis=0))

    # --encoding exact: the decode gives the part back to the OBJ's 9 digits
    assert run("encode", part, "-o", feats, "--encoding", "exact", "-q").exit_code == 0
    assert run("decode", feats, "-o", decoded, "--center", *center).exit_code == 0
    d, _ = meshio.load_mesh(decoded)
    assert np.linalg.norm(d - demo_part(), axis=1).max() < 1e-7 * np.linalg.norm(np.ptp(d, axis=0))


def test_obb_of_a_union_of_files(tmp_path):
    a, b = tmp_path / "a.obj", tmp_path / "b.obj"
    meshio.save_obj(a, T.vertices, T.faces)
    meshio.save_obj(b, T.vertices + [2.0, 0.0, 0.0], T.faces)
    numbers = np.array(run("obb", a, b, "-q").output.split(), dtype=float)
    assert np.allclose(numbers[:6], [1.0, 0.0, 0.0, 2.5, 0.5, 0.5])


def test_encode_against_a_given_reference(tmp_path):
    feats = tmp_path / "g.npy"
    result = run("encode", fixture_path("acap_golden", "deformed.obj"),
                 "--reference", fixture_path("acap_golden", "reference.obj"), "-o", feats)  # fmt: skip
    assert result.exit_code == 0
    assert np.load(feats).shape == (1154, 9)


def test_bad_inputs_give_one_line_and_exit_1(tmp_path):
    nan_obj = tmp_path / "nan.obj"
    nan_obj.write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    junk = tmp_path / "junk.npy"
    junk.write_text("not numpy")
    short = tmp_path / "short.npy"
    np.save(short, np.zeros((10, 9)))
    box = tmp_path / "box.obj"
    meshio.save_obj(box, T.vertices, T.faces)
    cases = [
        (("obb", tmp_path / "missing.obj"), "missing.obj: no such file"),
        (("obb", nan_obj), "NaN"),
        (("encode", box, "--reference", fixture_path("acap_golden", "reference.obj"), "-o", tmp_path / "x.npy"),
         "box.obj: has 5402 vertices, the reference has 1154"),
        (("decode", junk, "-o", tmp_path / "x.obj"), "junk.npy: not a readable .npy"),
        (("decode", short, "-o", tmp_path / "x.obj"), "short.npy: expected (k, 5402, 9)"),
    ]  # fmt: skip
    for args, message in cases:
        result = run(*args)
        assert result.exit_code == 1, args
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], result.output


def test_demo_part_writes_its_files(tmp_path):
    from acapkit.demo import run_demo

    summary = run_demo(str(tmp_path / "part"))
    for name in ("template.obj", "part.obj", "decoded.obj", "features.npy", "box.json", "demo.png", "summary.json"):
        assert (tmp_path / "part" / name).stat().st_size > 0
    assert summary["decode_error_over_diagonal"]["max"] < 2e-3
    assert json.loads((tmp_path / "part" / "summary.json").read_text()) == json.loads(json.dumps(summary))


def test_dsgnet_info_checks_the_torch_decode():
    from dsgnet.cli import main as dsgnet_main

    result = invoke(dsgnet_main, "info")
    assert result.exit_code == 0 and "max |diff|" in result.output
    result = invoke(dsgnet_main, "info", "--device", "nonsense")
    assert result.exit_code == 1 and "Traceback" not in result.output
