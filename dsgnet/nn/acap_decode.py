"""Differentiable ACAP decode in torch, for the network's vertex loss.

A port of :func:`acapkit.geometry.acap.decode`: Rodrigues, ``T = R S``, the right-hand side
``b_i = sum_j (c_ij/2)(T_i + T_j)(p_i - p_j)`` and one Laplacian solve with vertex 0
pinned, re-centred to the part centre. The operators come from acapkit's
:class:`~acapkit.geometry.acap.ACAPReference` (nothing geometric is re-derived here) and the
module is tested against the numpy decode.

Without a gradient to keep (inference, ``torch.no_grad``) on the CPU the whole decode is
acapkit's numpy one (:func:`acapkit.geometry.acap.decode`; its float32 kernels are 1.1-1.3x faster
than the torch ops); with one, ``T`` comes from torch ops in the same layout (tested
against each other).

The solve is linear with a symmetric matrix, so its backward pass is the same solve
applied to the incoming gradient. On CPU it uses acapkit's cached sparse Cholesky
(:attr:`~acapkit.geometry.acap.ACAPReference.cholesky`, all of a batch's columns in one solve);
on other devices a dense inverse held on the device (one matrix product per batch).
"""

import warnings

import numpy as np
import torch

from acapkit.geometry import acap
from acapkit.geometry.acap import as_reference
from dsgnet.nn.sparse_matmul import csr_matmul

#: Channels of the stretch entries ``S[x, y]``, row-major (S is symmetric).
_STRETCH = [3, 4, 5, 4, 6, 7, 5, 7, 8]


class _PinnedSolve(torch.autograd.Function):
    """``x = A^-1 b`` for the Laplacian ``A`` with vertex 0 pinned: ``(n, c) -> (n, c)``,
    row 0 of ``b`` ignored and row 0 of ``x`` zero. ``A`` is symmetric, so the backward
    pass is the same solve."""

    @staticmethod
    def forward(ctx, b, decoder):
        ctx.decoder = decoder
        return decoder._solve(b)

    @staticmethod
    def backward(ctx, grad):
        return ctx.decoder._solve(grad), None


class SparseOperator:
    """A fixed sparse matrix ``A`` ``(n_out, n_in)`` as a differentiable map ``(n_in, k) -> (n_out, k)``.

    On the CPU the products run in :func:`dsgnet.nn.sparse_matmul.csr_matmul` (numba's compiled
    kernel, bit-identical to scipy's and 2.5-4x faster; scipy without numba: either is
    faster than torch's CSR product there, and shares the tensors' memory); elsewhere as
    torch CSR tensors on the device. Either way the transpose for the backward pass is built once, per device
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
    return torch.from_numpy(csr_matmul(A, np.ascontiguousarray(x.detach().numpy())))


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
      ``sparse``: acapkit's sparse Cholesky on the CPU (float64 internally); ``dense``: a dense inverse
      on the module's device; ``auto`` picks sparse on CPU, dense elsewhere.
    chunk : int
      Parts decoded together; larger batches are split (the result is the same).

    Shapes
    ------
    forward(features: FloatTensor (B, V, 9), center: FloatTensor (B, 3) or None)
      -> FloatTensor (B, V, 3)
    """

    def __init__(self, reference=None, backend="auto", chunk=8):
        super().__init__()
        self.chunk = int(chunk)
        if backend not in ("auto", "sparse", "dense"):
            raise ValueError(f"unknown backend {backend!r}")
        self.reference = as_reference(reference)
        self.backend = backend
        self._rhs = SparseOperator(self.reference.rhs_by_vertex)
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
        inputs = (features,) if center is None else (features, center)
        keep_graph = torch.is_grad_enabled() and any(x.requires_grad for x in inputs)
        if features.device.type == "cpu" and not keep_graph:
            # nothing to differentiate: acapkit's numpy decode (its float32 kernels beat the ops below)
            c = None if center is None else center.detach().reshape(B, 3).numpy()
            v = acap.decode(features.detach().numpy(), self.reference, c, check_finite=False)
            return torch.from_numpy(v).to(features.dtype)
        if B > self.chunk:  # a few parts at a time keep the elementwise work in cache (1000 at once: 6x slower)
            c = None if center is None else center.reshape(B, 3)
            spans = [slice(i, i + self.chunk) for i in range(0, B, self.chunk)]
            return torch.cat([self(features[s], None if c is None else c[s]) for s in spans])
        # (vertex, part) innermost, as acapkit's batched decode: entries (x, y, vertex, part)
        # are the right operand of rhs_by_vertex and the right-hand sides come out (vertex, (x, part))
        T = torch.stack(_gradient_entries(features.permute(2, 1, 0))).reshape(9 * n, B)
        b = self._rhs(T).reshape(n, 3 * B)
        p = _PinnedSolve.apply(b, self)
        target = self.reference_mean.to(p).expand(B, 3) if center is None else center.reshape(B, 3)
        p = p + (target.T.reshape(1, 3 * B) - p.mean(dim=0, keepdim=True))  # one pass over p
        return p.reshape(n, 3, B).permute(2, 0, 1)

    def _use_dense(self, device):
        return self.backend == "dense" or (self.backend == "auto" and device.type != "cpu")

    def _solve(self, b):
        """``(n, c) -> (n, c)``: the pinned solve of rows 1..n-1, row 0 zero."""
        if self._use_dense(b.device):
            inv = self._dense_inverse
            if inv is None or inv.device != b.device or inv.dtype != b.dtype:
                A = self.reference.laplacian[1:, 1:].toarray()
                inv = torch.linalg.inv(torch.as_tensor(A, device=b.device, dtype=torch.float64))
                self._dense_inverse = inv = inv.to(b.dtype)
            return torch.cat([torch.zeros_like(b[:1]), inv @ b[1:]])
        x = np.empty(b.shape)
        x[0] = 0.0
        self.reference.solve_pinned(b[1:].detach().cpu().numpy(), out=x[1:])
        return torch.as_tensor(x, dtype=b.dtype, device=b.device)


def deformation_from_features(features, channels_first=False):
    """``T = exp(K) S`` per vertex, differentiable.

    ``(..., 9) -> (..., 3, 3)``, or with ``channels_first`` ``(9, ...) -> (3, 3, ...)``
    (the batched decode's layout: whole contiguous arrays per entry). Same channels and
    formulas as :func:`acapkit.geometry.acap.deformation_from_features`.
    """
    if not channels_first:
        return deformation_from_features(torch.movedim(features, -1, 0), True).movedim(0, -1).movedim(0, -1)
    return torch.stack(_gradient_entries(features)).reshape((3, 3) + features.shape[1:])


def _gradient_entries(features):
    """The nine entries ``T[x, y]`` (row-major) of ``exp(K) S`` of channels-first features ``(9, ...)``."""
    f = features.contiguous()
    wx, wy, wz = -f[2], f[1], -f[0]
    # half-angle Rodrigues (as numpy's): no cancellation at small angles; the angle is
    # sqrt(t^2 + 1e-24), so its gradient is finite at zero (both coefficients multiply w)
    t = torch.sqrt(wx * wx + wy * wy + wz * wz + 1e-24)
    h = 0.5 * t
    s = torch.sin(h)
    st = s / t
    a = 2.0 * st * torch.cos(h)
    b = 2.0 * st * st
    c = 1.0 - 2.0 * s * s
    bx, by, bz = b * wx, b * wy, b * wz
    bxy, bxz, byz = bx * wy, bx * wz, by * wz
    ax, ay, az = a * wx, a * wy, a * wz
    R = ((c + bx * wx, bxy - az, bxz + ay), (bxy + az, c + by * wy, byz - ax), (bxz - ay, byz + ax, c + bz * wz))
    S = [f[k] for k in _STRETCH]
    # entry by entry on (parts, vertices) tensors: 20-30% faster than one broadcast
    # (3, 3, 3, ...) product and its sum, the backward pass as fast
    return [R[x][0] * S[y] + R[x][1] * S[3 + y] + R[x][2] * S[6 + y] for x in range(3) for y in range(3)]
