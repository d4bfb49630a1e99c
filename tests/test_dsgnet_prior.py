"""Priors of generated codes: N(0, I) and the Gaussian fitted to the training codes."""

import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from acapkit.errors import InputError
from dsgnet import api, apps
from dsgnet import evaluate as ev
from dsgnet.apps import prior
from dsgnet.cli import main
from dsgnet.runs import load_run, seeded_normal


@pytest.fixture(scope="module")
def run(tiny_run):
    """The tiny run (conftest), loaded."""
    return load_run(tiny_run)


def test_fitted_gaussian_has_the_mixtures_moments(rng):
    means = rng.normal(size=(7, 5)) * [1.0, 2.0, 0.1, 3.0, 0.5]
    variances = rng.uniform(0.01, 0.2, size=(7, 5))
    g = prior.fit_gaussian(means, variances)
    assert np.allclose(g.mean, means.mean(0))
    covariance = np.cov(means.T, bias=True) + np.diag(variances.mean(0))
    assert np.allclose(g.factor @ g.factor.T, covariance)
    assert np.allclose(g.factor, np.tril(g.factor))
    # draws of the mixture itself have the same two moments
    pick = rng.integers(0, 7, 200_000)
    draws = means[pick] + rng.normal(size=(200_000, 5)) * np.sqrt(variances[pick])
    assert np.allclose(np.cov(draws.T), covariance, atol=0.05)
    z = g.map(torch.as_tensor(rng.normal(size=(100_000, 5))))
    assert z.dtype == torch.float32
    assert np.allclose(np.cov(z.numpy().T), covariance, atol=0.05)
    # fewer shapes than dimensions: the mean posterior variance keeps it positive definite
    thin = prior.fit_gaussian(means[:2], variances[:2])
    assert np.all(np.linalg.eigvalsh(thin.factor @ thin.factor.T) > 0.005)
    with pytest.raises(ValueError):
        prior.fit_gaussian(means[:0], variances[:0])


def test_standard_prior_keeps_the_seeded_draws(run):
    z_s, z_g = prior.prior_codes(run, 3, seed=5, prior="standard")
    z = seeded_normal(6, run.model.config.latent, 5)
    assert torch.equal(z_s, z[:3]) and torch.equal(z_g, z[3:])
    with pytest.raises(InputError, match="--prior"):
        prior.prior_codes(run, 3, prior="wide")


def test_fitted_prior_is_fitted_to_the_training_codes(run):
    train = run.shards.split("train")
    (mu_s, var_s), (mu_g, var_g) = run.encode_posteriors(train)
    assert mu_s.shape == var_s.shape == (len(train), run.model.config.latent)
    assert torch.all(var_s > 0) and torch.all(var_g > 0)
    assert torch.allclose(run.encode(train)[0], mu_s)
    fitted = prior.fit_prior(run)
    assert fitted.n_shapes == len(train)
    assert np.allclose(fitted.structure.mean, mu_s.double().mean(0).numpy())
    assert np.allclose(fitted.geometry.mean, mu_g.double().mean(0).numpy())
    few = prior.fit_prior(run, max_shapes=2)
    assert few.n_shapes == 2
    z_s, z_g = prior.prior_codes(run, 4, seed=1, prior="fitted", fitted=fitted)
    again = prior.prior_codes(run, 4, seed=1, prior="fitted")
    assert torch.allclose(z_s, again[0]) and torch.allclose(z_g, again[1])  # the same seed, the same codes
    assert not torch.allclose(z_s, prior.prior_codes(run, 4, seed=1, prior="standard")[0])


def test_generate_and_explore_take_the_prior(run, tmp_path):
    shapes = api.generate(run, 2, seed=0, prior="fitted")
    assert len(shapes) == 2
    plan = apps.plan_generate(run, 2, prior="fitted")
    assert plan.meta["prior"] == "fitted"
    explored = apps.plan_explore(run, run.shards.ids[0], fix="structure", n=2, prior="fitted")
    z = prior.fit_prior(run).geometry.map(seeded_normal(2, run.model.config.latent, 0))
    assert torch.allclose(torch.stack([explored.items[2].z_g, explored.items[3].z_g]), z)
    result = CliRunner().invoke(main, ["generate", run.path, "--n", "1", "--prior", "fitted", "-o", tmp_path / "g",
                                       "--max-parts", "4", "--max-depth", "1"])  # fmt: skip
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["generate", run.path, "--n", "1", "--prior", "wide", "-o", tmp_path / "h"])
    assert result.exit_code != 0 and "wide" in result.output


def test_generation_benchmark_reports_its_prior(run):
    res = ev.evaluate_generation(run, n=3, points=64, limits=(4, 1), workers=1, split="all", prior="fitted")
    assert res.figures["prior"] == "fitted" and res.figures["seconds_prior"] >= 0
    header, rows = ev.table_rows("generation", [res])
    assert rows[0][header.index("prior")] == "fitted"


def test_cli_prior_choices_are_the_modules():
    import dsgnet.cli.apps as cli_apps

    assert tuple(cli_apps.prior_option(lambda: None).__click_params__[0].type.choices) == prior.PRIORS


def test_fitted_prior_survives_bad_codes_and_small_shards(run, monkeypatch):
    latent = run.model.config.latent
    calls = []
    real = run.encode_posteriors

    def counted(ids, *args):
        calls.append(len(ids))
        return real(ids, *args)

    monkeypatch.setattr(run, "encode_posteriors", counted)
    cache = os.path.join(run.path, prior.CACHE)
    if os.path.exists(cache):
        os.remove(cache)
    prior.prior_codes(run, 2)
    assert len(calls) == 1  # one fit serves both spaces
    monkeypatch.setattr(run.shards, "split", lambda name: [])
    assert prior.fit_prior(run).n_shapes == len(run.shards.ids)  # no training split: every shape
    with pytest.raises(InputError, match="'val' split is empty"):
        prior.fit_prior(run, split="val")
    os.remove(cache)
    nan = torch.full((3, latent), float("nan"))
    monkeypatch.setattr(run, "encode_posteriors", lambda ids, *a: ((nan, nan.abs()), (nan, nan.abs())))
    with pytest.raises(InputError, match="--prior standard"):
        prior.prior_codes(run, 2)
    with pytest.raises(ValueError, match="not finite"):
        prior.fit_gaussian(np.full((2, 3), np.nan), np.ones((2, 3)))
    # variances that underflow to 0 with fewer codes than dimensions still factor
    g = prior.fit_gaussian(np.eye(3)[:2], np.zeros((2, 3)))
    assert np.isfinite(g.factor).all()


def test_a_fit_is_kept_in_the_run_folder_until_the_checkpoint_changes(run, monkeypatch):
    cache = os.path.join(run.path, prior.CACHE)
    first = prior.fit_prior(run)
    assert os.path.isfile(cache)
    real, calls = run.encode_posteriors, []
    monkeypatch.setattr(run, "encode_posteriors", lambda ids, *a: calls.append(ids) or real(ids, *a))
    again = prior.fit_prior(run)
    assert not calls  # read back, not refitted
    assert np.array_equal(again.structure.factor, first.structure.factor) and again.n_shapes == first.n_shapes
    prior.fit_prior(run, max_shapes=2)  # other shapes: refitted
    assert len(calls) == 1
    checkpoint = os.path.join(run.path, "checkpoint.pt")
    stat = os.stat(checkpoint)
    os.utime(checkpoint, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # a new checkpoint: refitted
    prior.fit_prior(run)
    assert len(calls) == 2
    with open(cache, "wb") as fh:
        fh.write(b"not an npz")  # damaged: refitted and rewritten
    assert np.allclose(prior.fit_prior(run).geometry.mean, first.geometry.mean)
    assert len(calls) == 3 and prior.fit_prior(run) is not None and len(calls) == 3
    monkeypatch.setattr(prior, "write_atomic", lambda *a, **k: (_ for _ in ()).throw(OSError("read-only")))
    os.remove(cache)
    assert prior.fit_prior(run).n_shapes == first.n_shapes  # an unwritable folder only costs the refit
    assert not os.path.exists(cache)
    prior.fit_prior(run, cache=False)
    assert len(calls) == 5
