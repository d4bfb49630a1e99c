"""Linear layers made fast on the CPU: narrow ones by pairing rows, wide ones in bfloat16."""

import torch
from torch import nn
from torch.nn import functional as F


def narrow_linear(layer, x):
    """``layer(x)`` for an ``nn.Linear`` with few channels applied to many rows.

    On the CPU the GEMM runs 2-3x below memory speed when the inner dimension is 8 or
    9 (the part VAE's channels); pairing rows, ``x`` as ``(n/2, 2 c_in)`` times
    ``diag(W^T, W^T)``, doubles it for the same result (measured here: 294k rows of 8
    channels, 4.3 ms instead of 9.6 forward and 3.7 instead of 12 for the weight's gradient).
    """
    n = x.numel() // x.shape[-1]
    if n % 2 or x.device.type != "cpu":
        return layer(x)
    w = layer.weight.t()
    pair = torch.block_diag(w, w)
    rows = x.reshape(n // 2, 2 * x.shape[-1])
    y = rows @ pair if layer.bias is None else torch.addmm(layer.bias.repeat(2), rows, pair)
    return y.reshape(*x.shape[:-1], layer.out_features)


def native_bfloat16():
    """True when this CPU multiplies bfloat16 matrices in hardware (AVX-512 BF16 or AMX):
    there a bfloat16 product of the part VAE's widest layers runs 4-5x faster than float32."""
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


class WideLinear(nn.Linear):
    """``nn.Linear`` that multiplies in bfloat16 while training when :attr:`low_precision` is set.

    For the part VAE's widest layers (``10816 x 256``, most of a step's floating-point
    work). Mixed precision as on GPUs: the weights stay float32 (the optimiser updates
    them); inputs and weights are rounded to bfloat16 for the product, which accumulates
    in float32, is rounded to bfloat16 and returned as float32 (the gradients likewise).
    Only products whose gradient is taken are rounded: evaluation (``model.eval()``) and
    anything under ``torch.no_grad()`` (the checkpoint's code statistics) run in float32.
    The same parameters as ``nn.Linear``, so checkpoints do not depend on it.
    """

    low_precision = False

    def forward(self, x):
        if not (self.low_precision and self.training and torch.is_grad_enabled()):
            return super().forward(x)
        bias = None if self.bias is None else self.bias.bfloat16()
        return F.linear(x.bfloat16(), self.weight.bfloat16(), bias).float()
