"""The box of a node from its geometry and structure codes."""

import torch
from torch import nn
from torch.nn import functional as F

from dsgnet.nn.blocks import SLOPE


class BoxHead(nn.Module):
    """Box of a node from its geometry and structure features.

    ``(n, feat), (n, feat) -> (n, 12)`` StructureNet box: centre, size, xdir, ydir (unit
    and orthogonal by Gram-Schmidt).
    """

    def __init__(self, feat, hidden):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * feat, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 12))

    def forward(self, geometry, structure):
        raw = self.mlp(torch.cat([geometry, structure], dim=-1))
        x = F.normalize(raw[..., 6:9], dim=-1)
        y = raw[..., 9:12]
        y = F.normalize(y - (y * x).sum(-1, keepdim=True) * x, dim=-1)
        return torch.cat([raw[..., :6], x, y], dim=-1)
