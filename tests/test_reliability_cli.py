"""Issue 15: bad input on the command line gives one line and an exit code, never a traceback.

click's test runner catches an exception that escapes a command and keeps it in
``result.exception`` (the output shows nothing of it), so ``"Traceback" not in
result.output`` can never fail. :func:`invoke` asserts that nothing but a clean exit
escaped; the other CLI test files use it too.
"""

import traceback

import numpy as np
from click.testing import CliRunner

from acapkit.cli import main
from acapkit.demo import demo_part
from acapkit.geometry import acap
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio

T = get_template()


def invoke(command, *args, **kwargs):
    """Run a click command; fail the test if an exception other than a clean exit escaped."""
    result = CliRunner().invoke(command, [str(a) for a in args], **kwargs)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        trace = "".join(traceback.format_exception(*result.exc_info))
        raise AssertionError(f"an exception escaped the command:\n{trace}\noutput:\n{result.output}")
    return result


def error_line(result):
    """The one error line of a failed command (and check there is exactly one)."""
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


def test_invoke_fails_when_an_exception_escapes():
    import click

    @click.command()
    def boom():
        raise ValueError("escaped")

    result = CliRunner().invoke(boom, [])
    assert "Traceback" not in result.output  # the old check passes on a crash
    try:
        invoke(boom)
    except AssertionError as exc:
        assert "ValueError: escaped" in str(exc)
    else:
        raise AssertionError("invoke let an escaped exception pass")


# -- decode -------------------------------------------------------------------------------


def _features(tmp_path, array, name="f.npy"):
    path = tmp_path / name
    np.save(path, array)
    return path


def test_decode_of_overflowing_features_is_refused(tmp_path):
    f = acap.encode(demo_part(), T, encoding="reference")
    f[:] = 1e300
    out = tmp_path / "out.obj"
    line = error_line(invoke(main, "decode", _features(tmp_path, f), "-o", out))
    assert "f.npy: decode to NaN or infinite positions" in line and not out.exists()


def test_decode_with_a_nan_centre_is_refused(tmp_path):
    f = acap.encode(demo_part(), T, encoding="reference")
    out = tmp_path / "out.obj"
    line = error_line(invoke(main, "decode", _features(tmp_path, f), "-o", out, "--center", "nan", "0", "0"))
    assert "--center: must be three finite numbers" in line and not out.exists()


def test_decode_of_an_empty_file_names_it(tmp_path):
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    line = error_line(invoke(main, "decode", empty, "-o", tmp_path / "out.obj"))
    assert "empty.npy: is empty" in line
    line = error_line(invoke(main, "decode", _features(tmp_path, np.zeros((0, 9))), "-o", tmp_path / "out.obj"))
    assert "expected (V, 9) or (k, V, 9) numbers" in line


def test_decode_of_k_parts_writes_k_meshes(tmp_path):
    one = acap.encode(demo_part(), T, encoding="reference")
    f = np.stack([one, acap.encode(T.vertices * 2, T, encoding="reference")])
    out = tmp_path / "out.obj"
    result = invoke(main, "decode", _features(tmp_path, f), "-o", out)
    assert result.exit_code == 0, result.output
    assert not out.exists() and "wrote 2 parts" in result.output
    v0, faces = meshio.load_mesh(tmp_path / "out_000.obj")
    v1, _ = meshio.load_mesh(tmp_path / "out_001.obj")
    assert np.array_equal(faces, T.faces)
    assert np.allclose(v0, acap.decode(one), atol=1e-8) and np.ptp(v1, axis=0).max() > 0.99


# -- encode -------------------------------------------------------------------------------


def test_encode_of_a_part_scaled_by_1e200_is_refused(tmp_path):
    part = tmp_path / "huge.obj"
    meshio.save_obj(part, demo_part() * 1e200, T.faces)
    out = tmp_path / "f.npy"
    line = error_line(invoke(main, "encode", part, "-o", out))
    assert "huge.obj: cannot be encoded" in line and "overflow" in line and not out.exists()


def test_encode_of_a_part_collapsed_to_a_point_is_refused(tmp_path):
    part = tmp_path / "point.obj"
    meshio.save_obj(part, np.zeros_like(T.vertices) + [1.0, 2.0, 3.0], T.faces)
    out = tmp_path / "f.npy"
    line = error_line(invoke(main, "encode", part, "-o", out))
    assert "point.obj: is collapsed to one point (1 2 3)" in line and not out.exists()


def test_the_command_lines_show_the_library_warnings_once(capsys):
    import logging

    from acapkit.cli import logs

    logs.install()
    logs.install()  # every command's group callback installs it: still one handler
    logging.getLogger("pipelines.preprocess").warning("%s: cannot lock the output folder", "OUT")
    logging.getLogger("dsgnet.train").info("not shown: below warning")
    assert capsys.readouterr().err == "warning: OUT: cannot lock the output folder\n"
