"""Small pieces every network shares: the activation, the Gaussian KL, boxes as points and their Chamfer distance."""

import numpy as np
import torch
from torch.nn import functional as F

#: LeakyReLU slope (StructureNet's MLPs use LeakyReLU; the paper: no batch norm).
SLOPE = 0.1


def act(x):
    return F.leaky_relu(x, SLOPE)


def kl_divergence(mu, logvar):
    """``(B, L) -> (B,)``: KL of N(mu, exp(logvar)) from N(0, I)."""
    return -0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp()).sum(dim=-1)


# -- boxes as points ---------------------------------------------------------------------

#: The 26 surface points of the unit cube's 3x3x3 lattice (corners, edge midpoints, face centres).
_LATTICE = np.array([(x, y, z) for x in (-0.5, 0, 0.5) for y in (-0.5, 0, 0.5) for z in (-0.5, 0, 0.5)
                     if (x, y, z) != (0, 0, 0)])  # fmt: skip


def box_points(boxes):
    """``(..., 12) -> (..., 26, 3)``: surface points of StructureNet boxes."""
    u = torch.as_tensor(_LATTICE, dtype=boxes.dtype, device=boxes.device)
    center, size, x, y = boxes[..., 0:3], boxes[..., 3:6], boxes[..., 6:9], boxes[..., 9:12]
    z = torch.cross(x, y, dim=-1)
    axes = torch.stack([x, y, z], dim=-1) * size[..., None, :]  # columns scaled
    return center[..., None, :] + torch.einsum("...ij,pj->...pi", axes, u)


def point_chamfer(a, b):
    """``(..., n, 3), (..., m, 3) -> (...)``: mean squared nearest distance, both ways, summed."""
    d = (a[..., :, None, :] - b[..., None, :, :]).pow(2).sum(-1)
    return d.min(dim=-1).values.mean(-1) + d.min(dim=-2).values.mean(-1)
