"""Where new shapes' codes come from: a Gaussian fitted to the training shapes' codes (the
default), or the paper's ``N(0, I)``.

A VAE trained for hours rather than the paper's days has codes that fill only part of
``N(0, I)``: the latent normalisation gives every coordinate zero mean and unit variance
over the training shapes, but their codes lie near a few directions of the 128 (90% of
the variance in 5 on a 1486-step SynChair run), so most standard-normal draws are unlike
any code the decoder has seen (docs/benchmarks.md measures what that does to
generation: coverage and quality about 1.5-2x worse). The **fitted** prior is the
Gaussian with the mean and covariance of the aggregate posterior, the mixture of the
training shapes' posteriors ``N(mu_i, diag(sigma_i^2))``: mean ``mean(mu_i)``, covariance
``cov(mu_i) + mean(diag(sigma_i^2))`` (the covariance of the means, population-normalised,
plus the mean posterior variance; positive definite). Structure and geometry codes are
fitted and drawn independently, as the paper draws them.

The same ``seed`` gives the same standard-normal draws under both priors (the fitted one
maps them through its mean and Cholesky factor), so ``--prior`` changes only the map. A
fit is kept in the run folder (:data:`CACHE`) and reused while the checkpoint and the
fitted shapes stay the same.
"""

import hashlib
import os
from dataclasses import dataclass

import numpy as np
import torch

from acapkit.errors import InputError
from acapkit.io.atomic import write_atomic
from dsgnet.runs import seeded_normal
from dsgnet.train.trainer import CHECKPOINT

#: The choices of :func:`prior_codes` (``--prior``).
PRIORS = ("standard", "fitted")
#: Training shapes a fitted prior is estimated from at most (a seeded subset beyond it):
#: enough for a 128-dimensional covariance, bounded time on the full SynChair (8100).
MAX_FIT_SHAPES = 1000
#: The fitted prior, in the run folder: refitted when the checkpoint or the shapes change.
CACHE = "prior.npz"


@dataclass
class CodeGaussian:
    """``N(mean, factor factor^T)`` over codes of one latent space.

    Attributes
    ----------
    mean : (L,) float64
    factor : (L, L) float64   lower-triangular Cholesky factor of the covariance
    """

    mean: np.ndarray
    factor: np.ndarray

    def map(self, normal):
        """Standard-normal draws ``(n, L)`` (a tensor) -> draws of this Gaussian, float32."""
        z = self.mean + normal.double().numpy() @ self.factor.T
        return torch.as_tensor(z, dtype=torch.float32)


@dataclass
class FittedPrior:
    """The structure and geometry Gaussians of a run's training codes (:func:`fit_prior`)."""

    structure: CodeGaussian
    geometry: CodeGaussian
    n_shapes: int


def fit_gaussian(means, variances):
    """The Gaussian with the moments of a mixture of diagonal Gaussians.

    Parameters
    ----------
    means, variances : (n, L) float   each component's mean and per-coordinate variance

    Returns
    -------
    CodeGaussian   mean ``means.mean(0)``, covariance ``cov(means) + diag(variances.mean(0))``
      (plus 1e-9 of its mean diagonal, so that it factors where the variances underflow)
    """
    means = np.asarray(means, dtype=np.float64)
    variances = np.asarray(variances, dtype=np.float64)
    if means.ndim != 2 or len(means) == 0 or means.shape != variances.shape:
        raise ValueError(f"need (n, L) means and variances, got {means.shape} and {variances.shape}")
    if not (np.isfinite(means).all() and np.isfinite(variances).all()):
        raise ValueError("the codes are not finite")
    mean = means.mean(axis=0)
    centred = means - mean
    covariance = centred.T @ centred / len(means) + np.diag(variances.mean(axis=0))
    covariance[np.diag_indices_from(covariance)] += 1e-9 * max(np.trace(covariance) / len(mean), 1e-30)
    return CodeGaussian(mean, np.linalg.cholesky(covariance))


def fit_prior(run, split="train", max_shapes=MAX_FIT_SHAPES, seed=0, cache=True):
    """Fit the structure and geometry Gaussians to a split's codes (encoding every shape).

    Parameters
    ----------
    run : LoadedRun
    split : str        the shards' split to fit to (``"train"``, ``"val"``, ``"test"``, ``"all"``);
                       an empty ``"train"`` split (shards too small to split) means all shapes
    max_shapes : int   a seeded subset of this many where the split has more
    cache : bool       reuse and keep the fit in the run folder (:data:`CACHE`)

    Raises
    ------
    InputError   the split is empty, or the run's codes are not finite (a diverged run)
    """
    ids = list(run.shards.ids) if split == "all" else list(run.shards.split(split))
    if not ids and split == "train":
        ids = list(run.shards.ids)
    if not ids:
        raise InputError(run.shards.folder, f"the {split!r} split is empty: no codes to fit a prior to")
    if len(ids) > max_shapes:
        ids = [ids[k] for k in sorted(np.random.default_rng(seed).choice(len(ids), max_shapes, replace=False))]
    path, key = os.path.join(run.path, CACHE), _cache_key(run, ids)
    if cache and (fitted := _load(path, key)) is not None:
        return fitted
    (mu_s, var_s), (mu_g, var_g) = run.encode_posteriors(ids)
    try:
        gaussians = [fit_gaussian(mu.cpu(), var.cpu()) for mu, var in ((mu_s, var_s), (mu_g, var_g))]
    except ValueError as exc:
        raise InputError(run.path, f"cannot fit a prior to its training codes ({exc}; a diverged run?); "
                                   "--prior standard draws N(0, I) without them") from None  # fmt: skip
    fitted = FittedPrior(*gaussians, len(ids))
    if cache:
        _save(path, key, fitted)
    return fitted


def _cache_key(run, ids):
    """What a fit depends on: the checkpoint file (size, modification time, step) and the shapes."""
    stat = os.stat(os.path.join(run.path, CHECKPOINT))
    text = "\n".join([str(stat.st_size), str(stat.st_mtime_ns), str(run.step), *ids])
    return hashlib.sha256(text.encode()).hexdigest()


def _load(path, key):
    """The cached fit when its key matches; None where there is none or it is unreadable."""
    try:
        with np.load(path) as f:
            if str(f["key"]) != key:
                return None
            return FittedPrior(CodeGaussian(f["structure_mean"], f["structure_factor"]),
                               CodeGaussian(f["geometry_mean"], f["geometry_factor"]), int(f["n_shapes"]))  # fmt: skip
    except (OSError, KeyError, ValueError, EOFError):
        return None


def _save(path, key, fitted):
    """Keep a fit beside the checkpoint; a read-only run folder only costs the refit next time."""
    arrays = {"key": np.array(key), "n_shapes": np.array(fitted.n_shapes),
              "structure_mean": fitted.structure.mean, "structure_factor": fitted.structure.factor,
              "geometry_mean": fitted.geometry.mean, "geometry_factor": fitted.geometry.factor}  # fmt: skip
    try:
        write_atomic(path, lambda fh: np.savez(fh, **arrays), mode="wb")
    except OSError:
        pass


def prior_codes(run, n, seed=0, prior="fitted", fitted=None):
    """``n`` structure and geometry codes drawn from ``prior``: ``z_s, z_g`` ``(n, latent)`` float32.

    ``fitted``: a :class:`FittedPrior` to reuse (else :func:`fit_prior` of the run's
    training split, where ``prior == "fitted"``).
    """
    _check(prior)
    if prior == "fitted" and fitted is None:
        fitted = fit_prior(run)  # once for both spaces
    z = seeded_normal(2 * n, run.model.config.latent, seed)
    return space_codes(run, "structure", z[:n], prior, fitted), space_codes(run, "geometry", z[n:], prior, fitted)


def space_codes(run, space, normal, prior="fitted", fitted=None):
    """Standard-normal draws ``(n, latent)`` as codes of one latent space (``"structure"``
    or ``"geometry"``) under ``prior``."""
    _check(prior)
    if prior == "standard":
        return normal
    fitted = fitted or fit_prior(run)
    return getattr(fitted, space).map(normal)


def _check(prior):
    if prior not in PRIORS:
        raise InputError("--prior", f"must be one of {', '.join(PRIORS)}, got {prior!r}")
