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
def synchair_shards(tmp_path_factory):
    """Shards of four SynChair shapes (two structures, two geometries each: 10 and 16 parts)."""
    from acapkit import synchair
    from pipelines.preprocess import preprocess
    from pipelines.stages import Params

    root = tmp_path_factory.mktemp("synchair")
    synchair.generate(str(root / "shapes"), structures=[0, 21], variations=2, workers=1)
    params = Params(registration={"report_samples": 2000, "samples": 8000}, relation_samples=512)
    preprocess(str(root / "shapes"), str(root / "shards"), params, workers=2, log=lambda *_: None)
    return str(root / "shards")
