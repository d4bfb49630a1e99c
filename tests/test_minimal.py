"""acapkit as a bare install sees it: torch and every optional extra unimportable.

A subprocess blocks the optional packages (``sys.modules[name] = None`` makes their import
fail) and runs the public verbs and the command line; it must work, and a feature that
needs an extra must say which in one line.
"""

import os
import subprocess
import sys

CODE = r"""
import sys
for name in ("torch", "pymeshlab", "open3d", "tensorboard", "distributed", "tqdm.notebook"):
    sys.modules[name] = None
import numpy as np
import acapkit
from acapkit.datasets import procedural
t = acapkit.template()
options = acapkit.RegistrationOptions(levels=((15, 4, 2.0, 0.1), (30, 2, 0.3, 0.1)))
reg = acapkit.register(*procedural.cylinder(), options=options)
features = acapkit.encode(reg.vertices)
assert features.shape == (5402, 9) and acapkit.decode(features).shape == (5402, 3)
try:
    acapkit.register(*procedural.cylinder(), repair=True)
    raise SystemExit("repair without pymeshlab should fail")
except acapkit.MissingExtra as exc:
    assert "pip install 'acapkit[remesh]'" in str(exc), exc
from click.testing import CliRunner
from acapkit.cli import main
out = sys.argv[1]
result = CliRunner().invoke(main, ["template", "-o", out + "/box.obj"])
assert result.exit_code == 0, result.output
result = CliRunner().invoke(main, ["view", out + "/box.obj"])
assert result.exit_code == 1 and "acapkit[viz]" in result.output, result.output
result = CliRunner().invoke(main, ["--help"])
assert "preprocess" in result.output and "view" in result.output
import dsgnet  # light: torch loads only when a function is used
try:
    dsgnet.load_run
    raise SystemExit("dsgnet.load_run without torch should fail")
except ImportError:
    pass
assert sys.modules["torch"] is None
print("minimal ok")
"""


def test_acapkit_works_without_torch_and_the_extras(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", CODE, str(tmp_path)], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stdout + result.stderr[-3000:]
    assert "minimal ok" in result.stdout
