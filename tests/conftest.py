import os

import numpy as np
import pytest

FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures")


def fixture_path(*parts):
    return os.path.join(FIXTURES, *parts)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def synchair_shapes(tmp_path_factory):
    """Four SynChair shapes (two structures, two geometries each: 10 and 16 parts)."""
    from acapkit import synchair

    root = tmp_path_factory.mktemp("synchair")
    synchair.generate(str(root / "shapes"), structures=[0, 21], variations=2, workers=1)
    return str(root / "shapes")


def _shards(shapes, out, acap_encoding):
    from pipelines.preprocess import preprocess
    from pipelines.stages import Params

    params = Params(registration={"report_samples": 2000, "samples": 8000}, relation_samples=512,
                    acap_encoding=acap_encoding)  # fmt: skip
    preprocess(shapes, str(out), params, workers=2, log=lambda *_: None)
    return str(out)


@pytest.fixture(scope="session")
def synchair_shards(synchair_shapes, tmp_path_factory):
    """Shards of :func:`synchair_shapes`, with the default (exact) ACAP features."""
    return _shards(synchair_shapes, tmp_path_factory.mktemp("shards"), "exact")


@pytest.fixture(scope="session")
def synchair_reference_shards(synchair_shapes, tmp_path_factory):
    """The same shapes' shards with the authors' one-ring features (smoother beside creases)."""
    return _shards(synchair_shapes, tmp_path_factory.mktemp("reference_shards"), "reference")
