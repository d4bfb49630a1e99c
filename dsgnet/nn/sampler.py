"""The root code's Gaussian sampler and the batch normalisation of its means."""

import torch
from torch import nn


class LatentNorm(nn.Module):
    """Batch normalisation of the codes' means, without a learned scale (BN-VAE, Zhu et al. 2020).

    Each dimension of the means is standardised over the batch (over all processes,
    under ``torch.distributed``) in training and by running statistics otherwise, so
    the codes of different shapes stay about one unit apart however small the
    encoder's differences are, and their spread matches the N(0, I) prior that
    generation samples from. ``(B, latent) -> (B, latent)``.
    """

    def __init__(self, latent, momentum=0.1, eps=1e-5):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.register_buffer("running_mean", torch.zeros(latent))
        self.register_buffer("running_var", torch.ones(latent))
        self.batch_stats = None

    def forward(self, x, reuse_batch_stats=False):
        """``reuse_batch_stats``: normalise with the statistics of the last training batch
        (the cycle's re-encoded codes are compared with the batch's own)."""
        if reuse_batch_stats and self.training and self.batch_stats is not None:
            mean, var = self.batch_stats
        elif self.training and _global_rows(x) > 1:
            mean, var = _batch_moments(x)
            with torch.no_grad():
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(var, self.momentum)
            self.batch_stats = (mean, var)
        else:
            mean, var = self.running_mean, self.running_var
        return (x - mean) * torch.rsqrt(var + self.eps)

    @torch.no_grad()
    def set_statistics(self, x):
        """Make the running statistics the exact moments of the rows of ``x`` ``(N, latent)``."""
        x64 = x.double()
        mean = x64.mean(0)
        self.running_mean.copy_(mean)
        self.running_var.copy_((x64 - mean).pow(2).mean(0))


def world_size():
    """Processes of the distributed run, 1 without one."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _global_rows(x):
    return len(x) * world_size()


def _batch_moments(x):
    """Mean and (biased) variance over the rows of ``x`` ``(B, n)``, over every process's rows.

    Summed in float64: the normalisation divides by the spread, which magnifies the
    rounding of the sums (and their order differs between one process and several).
    """
    x64 = x.double()
    if world_size() == 1:
        mean = x64.mean(0)
        return mean.to(x.dtype), (x64 - mean).pow(2).mean(0).to(x.dtype)
    import warnings

    from torch.distributed.nn.functional import all_reduce  # differentiable

    n = _global_rows(x)
    with warnings.catch_warnings():  # deprecated, but the differentiable one
        warnings.simplefilter("ignore", FutureWarning)
        mean = all_reduce(x64.sum(0)) / n
        var = all_reduce((x64 - mean).pow(2).sum(0)) / n
    return mean.to(x.dtype), var.to(x.dtype)


class Sampler(nn.Module):
    """Root feature -> Gaussian latent: ``(B, feat) -> z, mu, logvar`` each ``(B, latent)``.

    ``normalize``: the means go through :class:`LatentNorm`.
    """

    def __init__(self, feat, latent, logvar_init=-6.0, normalize=False):
        super().__init__()
        # no bias before the normalisation: its gradient would be zero but for rounding,
        # which Adam turns into full-size steps
        self.mu = nn.Linear(feat, latent, bias=not normalize)
        self.logvar = nn.Linear(feat, latent)
        self.norm = LatentNorm(latent) if normalize else None
        # Start nearly deterministic (std e^-3): at the default init the noise (std 1) is
        # ~20x the distance between different shapes' codes, and the decoder learns to
        # ignore the code before the encoder can separate shapes (posterior collapse).
        nn.init.zeros_(self.logvar.weight)
        nn.init.constant_(self.logvar.bias, logvar_init)

    def mean(self, x, reuse_batch_stats=False):
        """The codes' means ``(B, latent)`` (see :meth:`LatentNorm.forward`)."""
        mu = self.mu(x)
        return mu if self.norm is None else self.norm(mu, reuse_batch_stats)

    def forward(self, x, noise=None):
        """``noise`` (B, latent) standard normal samples, or None for the mean (no sampling)."""
        mu, logvar = self.mean(x), self.logvar(x)
        if noise is None:
            return mu, mu, logvar
        return mu + noise.to(mu) * torch.exp(0.5 * logvar), mu, logvar
