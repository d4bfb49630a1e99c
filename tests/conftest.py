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
    from acapkit.datasets import synchair
    from pipelines.preprocess import preprocess
    from pipelines.stages import Params

    root = tmp_path_factory.mktemp("synchair")
    synchair.generate(str(root / "shapes"), structures=[0, 21], variations=2, workers=1)
    params = Params(registration={"report_samples": 2000, "samples": 8000}, relation_samples=512)
    preprocess(str(root / "shapes"), str(root / "shards"), params, workers=2, log=lambda *_: None)
    return str(root / "shards")


@pytest.fixture(scope="module")
def tiny_run(synchair_shards, tmp_path_factory):
    """The folder of a run trained for 2 steps with a narrow network (junk shapes, real files)."""
    from dsgnet.model import Config
    from dsgnet.train.trainer import Options, Run

    out = tmp_path_factory.mktemp("tiny") / "run"
    config = Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4))
    options = Options(steps=2, batch_size=4, eval_every=0, checkpoint_every=2, vertex_parts=8, deterministic=True,
                      retain_freed_memory=True)
    Run(synchair_shards, out, options, config, log=lambda *_: None).train()
    return str(out)
