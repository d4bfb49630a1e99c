"""Differentiable ACAP decode in torch, for the network's vertex loss.

A port of :func:`acapkit.acap.decode`: Rodrigues, ``T = R S``, the right-hand side
``b_i = sum_j (c_ij/2)(T_i + T_j)(p_i - p_j)`` and one Laplacian solve with vertex 0
pinned, re-centred to the part centre. The operators come from acapkit's
:class:`~acapkit.acap.ACAPReference` (nothing geometric is re-derived here) and the
module is tested against the numpy decode.

The solve is linear with a symmetric matrix, so its backward pass is the same solve
applied to the incoming gradient. On CPU it uses acapkit's cached sparse LU; on other
devices a dense inverse held on the device (one matrix product per batch).
"""

import warnings

import numpy as np
import torch

from acapkit.acap import as_reference


class _PinnedSolve(torch.autograd.Function):
    """``x = A^-1 b`` for the pinned Laplacian ``A`` (symmetric): ``(n-1, c) -> (n-1, c)``."""

    @staticmethod
    def forward(ctx, b, decoder):
        ctx.decoder = decoder
        return decoder._solve(b)

    @staticmethod
    def backward(ctx, grad):
        return ctx.decoder._solve(grad), None


class SparseOperator:
    """A fixed sparse matrix ``A`` ``(n_out, n_in)`` as a differentiable map ``(n_in, k) -> (n_out, k)``.

    On the CPU the products run in scipy (its CSR kernel is 2-3x faster than torch's
    there, and it shares the tensors' memory); elsewhere as torch CSR tensors on the
    device. Either way the transpose for the backward pass is built once, per device
    and dtype, not per call.
    """

    def __init__(self, matrix):
        self.matrix = matrix.tocsr()
        self._cache = {}

    def __call__(self, x):
        return _SparseApply.apply(x, self)

    def pair(self, device, dtype):
        """``(A, A^T)`` for tensors on ``device`` of ``dtype``: scipy CSR on the CPU, torch CSR elsewhere."""
        key = (str(device), dtype)
        if key not in self._cache:
            mats = (self.matrix, self.matrix.T.tocsr())
            if torch.device(device).type == "cpu":
                np_dtype = torch.empty((), dtype=dtype).numpy().dtype
                self._cache[key] = tuple(m.astype(np_dtype) for m in mats)
            else:
                with warnings.catch_warnings():  # "sparse CSR support is in beta": matmul is all we use
                    warnings.simplefilter("ignore", UserWarning)
                    self._cache[key] = tuple(
                        torch.sparse_csr_tensor(m.indptr, m.indices, m.data, m.shape, dtype=dtype, device=device)
                        for m in mats
                    )
        return self._cache[key]


def _sparse_product(A, x):
    if x.device.type != "cpu":
        return A @ x
    y = A @ np.ascontiguousarray(x.detach().numpy())
    return torch.from_numpy(y)


class _SparseApply(torch.autograd.Function):
    """``y = A x`` for a :class:`SparseOperator` (its cached transpose serves the backward pass)."""

    @staticmethod
    def forward(ctx, x, op):
        A, At = op.pair(x.device, x.dtype)
        ctx.At = At
        return _sparse_product(A, x)

    @staticmethod
    def backward(ctx, grad):
        return _sparse_product(ctx.At, grad), None


class ACAPDecoder(torch.nn.Module):
    """Decode batches of ACAP features into vertex positions, differentiably.

    Parameters
    ----------
    reference : Template, ACAPReference or (vertices, faces), optional
      Mesh the features are relative to (default: the template box).
    backend : {"auto", "sparse", "dense"}
      ``sparse``: scipy LU on the CPU (float64 internally); ``dense``: a dense inverse
      on the module's device; ``auto`` picks sparse on CPU, dense elsewhere.

    Shapes
    ------
    forward(features: FloatTensor (B, V, 9), center: FloatTensor (B, 3) or None)
      -> FloatTensor (B, V, 3)
    """

    def __init__(self, reference=None, backend="auto"):
        super().__init__()
        if backend not in ("auto", "sparse", "dense"):
            raise ValueError(f"unknown backend {backend!r}")
        self.reference = as_reference(reference)
        self.backend = backend
        self._rhs = SparseOperator(self.reference.rhs_operator)
        self.register_buffer(
            "reference_mean",
            torch.as_tensor(self.reference.vertices.mean(axis=0)),
            persistent=False,
        )
        self._dense_inverse = None

    @property
    def n_vertices(self):
        return len(self.reference.vertices)

    def forward(self, features, center=None):
        if features.dim() != 3 or features.shape[1:] != (self.n_vertices, 9):
            raise ValueError(f"features must be (B, {self.n_vertices}, 9), got {tuple(features.shape)}")
        B, n = features.shape[:2]
        T = deformation_from_features(features)  # (B, n, 3, 3)
        b = self._rhs(T.reshape(B, 9 * n).T)  # (3n, B)
        b = b.reshape(n, 3, B).permute(0, 2, 1).reshape(n, 3 * B)
        x = _PinnedSolve.apply(b[1:], self)
        p = torch.cat([torch.zeros_like(b[:1]), x], dim=0)
        p = p.reshape(n, B, 3).permute(1, 0, 2)
        target = self.reference_mean.to(p) if center is None else center.reshape(-1, 1, 3)
        return p - p.mean(dim=1, keepdim=True) + target.reshape(-1, 1, 3)

    def _use_dense(self, device):
        return self.backend == "dense" or (self.backend == "auto" and device.type != "cpu")

    def _solve(self, b):
        if self._use_dense(b.device):
            inv = self._dense_inverse
            if inv is None or inv.device != b.device or inv.dtype != b.dtype:
                A = self.reference.laplacian[1:, 1:].toarray()
                inv = torch.linalg.inv(torch.as_tensor(A, device=b.device, dtype=torch.float64))
                self._dense_inverse = inv = inv.to(b.dtype)
            return inv @ b
        x = self.reference.solve_pinned(b.detach().cpu().numpy())
        return torch.as_tensor(x, dtype=b.dtype, device=b.device)


def deformation_from_features(features):
    """``T = exp(K) S`` per vertex: ``(..., 9) -> (..., 3, 3)``, differentiable.

    Same channels and formulas as :func:`acapkit.acap.deformation_from_features`; the
    small-angle branch avoids the ``sqrt`` at zero so gradients stay finite.
    """
    k01, k02, k12, s00, s01, s02, s11, s12, s22 = features.unbind(-1)
    wx, wy, wz = -k12, k02, -k01
    t2 = wx * wx + wy * wy + wz * wz
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    a = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(t)) / (t * t))
    c = torch.where(small, 1.0 - t2 / 2.0 + t2 * t2 / 24.0, torch.cos(t))
    R = [
        [c + b * wx * wx, b * wx * wy - a * wz, b * wx * wz + a * wy],
        [b * wx * wy + a * wz, c + b * wy * wy, b * wy * wz - a * wx],
        [b * wx * wz - a * wy, b * wy * wz + a * wx, c + b * wz * wz],
    ]
    S = [[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]]
    rows = [
        torch.stack([sum(R[r][k] * S[k][col] for k in range(3)) for col in range(3)], dim=-1)
        for r in range(3)
    ]
    return torch.stack(rows, dim=-2)
