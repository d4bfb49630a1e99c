"""DSG-Net from Python: load a trained run, then reconstruct, generate, mix and interpolate.

Each function returns :class:`~dsgnet.apps.ShapeGeometry` objects (``vertices (P, 5402,
3)`` on the template's faces, ``labels``, ``semantic_ids``, ``tree``), the same shapes the
``dsgnet`` commands write; :func:`save` writes one as part meshes, a GLB and its tree.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dsgnet.apps import ShapeGeometry, decoded_geometry, stored_geometry, write_shape
from dsgnet.apps.prior import prior_codes
from dsgnet.runs import LoadedRun, load_run

__all__ = ["LoadedRun", "ShapeGeometry", "decode", "generate", "interpolate", "load_run", "mix", "reconstruct",
           "save", "stored"]  # fmt: skip


def decode(run: LoadedRun, z_s: torch.Tensor, z_g: torch.Tensor, max_parts: int = 64) -> list[ShapeGeometry]:
    """Shapes from codes: ``z_s``, ``z_g`` Tensors of shape (N, latent)."""
    return [decoded_geometry(run, shape) for shape in run.decode(z_s, z_g, max_parts=max_parts)]


def stored(run: LoadedRun, shape_id: str) -> ShapeGeometry:
    """A shape of the run's shards as the network sees it (its features decoded)."""
    return stored_geometry(run, shape_id)


def reconstruct(run: LoadedRun, shape_ids: Sequence[str]) -> list[ShapeGeometry]:
    """Each stored shape decoded from its codes' means."""
    z_s, z_g = run.encode(list(shape_ids))
    return decode(run, z_s, z_g)


def generate(run: LoadedRun, n: int, seed: int = 0, prior: str = "fitted") -> list[ShapeGeometry]:
    """``n`` new shapes, their codes drawn from a seeded generator under ``prior``:
    ``"fitted"`` (a Gaussian fitted to the training shapes' codes, :mod:`dsgnet.apps.prior`) or
    ``"standard"`` (``N(0, I)``, the paper's)."""
    z_s, z_g = prior_codes(run, n, seed, prior)
    return decode(run, z_s, z_g)


def mix(run: LoadedRun, structure: str, geometry: str) -> ShapeGeometry:
    """Disentangled reconstruction: the structure code of one stored shape, the geometry code of another."""
    z_s, z_g = run.encode([structure, geometry])
    return decode(run, z_s[:1], z_g[1:])[0]


def interpolate(run: LoadedRun, a: str, b: str, steps: int = 5, mode: str = "joint") -> list[ShapeGeometry]:
    """``steps`` shapes from A to B: both codes (``joint``), or only ``structure`` / ``geometry``."""
    z_s, z_g = run.encode([a, b])
    t = torch.as_tensor(np.linspace(0.0, 1.0, steps), dtype=z_s.dtype, device=z_s.device)[:, None]
    zs = (1 - t) * z_s[0] + t * z_s[1] if mode in ("joint", "structure") else z_s[:1].expand(steps, -1)
    zg = (1 - t) * z_g[0] + t * z_g[1] if mode in ("joint", "geometry") else z_g[:1].expand(steps, -1)
    return decode(run, zs, zg)


def save(shape: ShapeGeometry, folder: str, fmt: str = "obj") -> list[str]:
    """Write one shape: a mesh per part (``obj`` or ``ply``), the merged GLB, the tree JSON; the paths."""
    return write_shape(shape, folder, fmt)
