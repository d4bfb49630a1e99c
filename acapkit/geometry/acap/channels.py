"""The nine ACAP channels and the 3x3 algebra around them.

The channel layout ``[K01, K02, K12, S00, S01, S02, S11, S12, S22]`` (a rotation log and a
symmetric stretch), features to deformation gradients ``T = exp(K) S`` (Rodrigues, by
Taylor sums where the angle is small), and the polar decomposition, cofactors and
determinants of stacked 3x3 matrices.
"""

import math

import numpy as np

N_CHANNELS = 9


IDENTITY_FEATURE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])


def pack_features(omega, S):
    """``(n, 3)`` rotation vectors and ``(n, 3, 3)`` stretches -> ``(n, 9)`` features."""
    return np.concatenate(
        [
            np.stack([-omega[..., 2], omega[..., 1], -omega[..., 0]], axis=-1),
            S[..., [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]],
        ],
        axis=-1,
    )


def unpack_features(features):
    """``(..., 9)`` features -> rotation vectors ``(..., 3)`` and stretches ``(..., 3, 3)``."""
    f = np.asarray(features, dtype=np.float64)
    omega = np.stack([-f[..., 2], f[..., 1], -f[..., 0]], axis=-1)
    s00, s01, s02, s11, s12, s22 = (f[..., k] for k in range(3, 9))
    S = np.stack(
        [np.stack([s00, s01, s02], -1), np.stack([s01, s11, s12], -1), np.stack([s02, s12, s22], -1)],
        axis=-2,
    )
    return omega, S


def deformation_from_features(features):
    """Deformation gradients ``T = exp(K) S`` of features, ``(..., 9) -> (..., 3, 3)``."""
    f = np.asarray(features, dtype=np.float64)
    # channels first and contiguous: elementwise work on strided views is several x slower
    channels = np.ascontiguousarray(np.moveaxis(f, -1, 0))
    T = np.einsum("xk...,ky...->...xy", _rotation_entries(channels), channels[_STRETCH].reshape((3, 3) + f.shape[:-1]))
    return np.ascontiguousarray(T)


#: Channels of the stretch entries ``S[x, y]``, row-major (S is symmetric).
_STRETCH = [3, 4, 5, 4, 6, 7, 5, 7, 8]


#: Where the nine channels go among the twelve of :meth:`ACAPReference.decode_columns`
#: (rotation, then ``S`` row-major).
_SPREAD = np.array([0, 1, 2, 3, 4, 5, 7, 8, 11])


def work_dtype(dtype):
    """The precision :func:`decode` computes ``T = R S`` and the right-hand sides in:
    float32 for float32 and narrower floats (the features' own precision, about 1e-7;
    numpy vectorises float32 ``sin`` and ``cos``, 15x faster than float64's), float64
    otherwise."""
    dtype = np.dtype(dtype)
    return np.dtype(np.float32) if dtype.kind == "f" and dtype.itemsize <= 4 else np.dtype(np.float64)


def batch_gradient_entries(features):
    """``T = exp(K) S`` of a batch in the batched decode's layout: ``(k, n, 9) -> (3, 3, n, k)``.

    ``[x, y, v, s]`` is ``T[x, y]`` of vertex ``v`` of part ``s``, in :func:`work_dtype`
    of the features: the parts innermost, so that every elementwise step works on whole
    contiguous ``(n, k)`` arrays and ``reshape(9 n, k)`` is the right operand of
    :attr:`ACAPReference.rhs_by_vertex`.
    """
    k, n = features.shape[:2]
    # channels K01, K02, K12 and the nine entries of S row-major
    channels = np.empty((12, n, k), work_dtype(features.dtype))
    for s in range(k):  # one 2-d transpose per part: 2x faster than one 3-d transpose
        channels[_SPREAD, :, s] = features[s].T
    channels[[6, 9, 10]] = channels[[4, 5, 8]]  # S10 = S01, S20 = S02, S21 = S12
    S = channels[3:].reshape((3, 3, n, k))
    return np.einsum("xz...,zy...->xy...", _rotation_entries(channels), S, out=np.empty_like(S))


def gradient_entries(channels, out=None):
    """``T = exp(K) S`` of channels-first features, entry by entry: ``(9, ...) -> (3, 3, ...)``.

    ``channels[c]`` is feature channel ``c`` (a contiguous array of any shape, e.g.
    ``(vertices, parts)`` in the batched decode); ``out[x, y]`` is ``T[x, y]``, in the
    channels' dtype (float32 or float64).
    """
    S = channels[_STRETCH].reshape((3, 3) + channels.shape[1:])
    if out is None:
        out = np.empty_like(S)
    return np.einsum("xz...,zy...->xy...", _rotation_entries(channels), S, out=out)


def _rotation_entries(channels):
    """Rodrigues' rotations ``exp(K)`` of channels-first features: ``(c, ...) -> (3, 3, ...)``
    (channels 0-2 read: K01, K02, K12; float32 or float64).

    ``R = cos(t) I + sin(t)/t [w]x + (1 - cos t)/t^2 w w^T`` (coefficients from
    :func:`_rodrigues_coefficients`), entry by entry on whole arrays (several times faster
    than batched 3x3 products); the product with ``S`` is one ``einsum`` (3x faster than
    its 45 elementwise operations).
    """
    dtype = channels.dtype
    k0, k1, k2 = channels[0], channels[1], channels[2]  # K01 = -w_z, K02 = w_y, K12 = -w_x
    a, b, c = _rodrigues_coefficients(k0, k1, k2)
    # R = c I + b w w^T + a K, entry by entry (w_x w_y = -K12 K02, w_x w_z = K12 K01,
    # w_y w_z = -K02 K01; w_x^2 = K12^2, ...)
    R = np.empty((3, 3) + k0.shape, dtype)
    bk0, bk2 = b * k0, b * k2
    nbk1 = np.multiply(b, k1, out=b)
    np.negative(nbk1, out=nbk1)
    for i, (bk, k) in enumerate(((bk2, k2), (nbk1, k1), (bk0, k0))):
        np.multiply(bk, k, out=R[i, i])
        if i == 1:
            np.subtract(c, R[i, i], out=R[i, i])
        else:
            R[i, i] += c
    ak = np.empty_like(k0)
    for i, j, bk, k, kr in ((0, 1, nbk1, k2, k0), (0, 2, bk0, k2, k1), (1, 2, nbk1, k0, k2)):
        m = np.multiply(bk, k, out=R[j, i])  # b w_i w_j
        np.multiply(a, kr, out=ak)  # a K[i, j]
        np.add(m, ak, out=R[i, j])
        m -= ak
    return R


#: Taylor coefficients, in ``h^2``, of ``sin(h)/h`` and ``cos(h)``: for ``h^2 <=``
#: :data:`_TAYLOR_HALF_ANGLE2` (rotations up to 3.16 rad, past the log map's pi) the first
#: omitted terms are below 1e-18, so the sums are exact to float64 rounding.
_SINC_TAYLOR = tuple((-1) ** i / math.factorial(2 * i + 1) for i in range(11))


_COS_TAYLOR = tuple((-1) ** i / math.factorial(2 * i) for i in range(12))


_TAYLOR_HALF_ANGLE2 = 2.5


def _rodrigues_coefficients(k0, k1, k2):
    """``sin(t)/t``, ``(1 - cos t)/t^2`` and ``cos t`` of the angles ``t = |(k0, k1, k2)|``.

    Written with the half angle ``h = t/2`` (``sin t / t = (sin h / h) cos h``,
    ``(1 - cos t)/t^2 = (sin h / h)^2 / 2``), which has no cancellation at small angles and
    no branch at ``t = 0``. In float64, where every angle is at most 3.16 rad (the log
    map's angles are at most pi; :func:`consistent_log` moves them past it only across
    large twists), the two half-angle functions are Taylor polynomials in ``h^2`` (48
    multiplies and adds: the rotations 1.8x faster than with float64 ``sin`` and ``cos``,
    which numpy does not vectorise); otherwise (float32, whose ``sin`` and ``cos`` are
    vectorised, or larger angles) ``sin`` and ``cos`` of ``h``. Returns new arrays of the
    inputs' dtype.
    """
    dtype = k0.dtype
    t2 = k0 * k0
    t2 += k1 * k1
    t2 += k2 * k2
    if dtype == np.float64 and t2.max(initial=0.0) <= 4.0 * _TAYLOR_HALF_ANGLE2:  # NaN fails
        h2 = t2 * 0.25
        sinc_h = _horner(h2, _SINC_TAYLOR)
        cos_h = _horner(h2, _COS_TAYLOR)
        a = np.multiply(sinc_h, cos_h, out=cos_h)  # sin(t) / t
        b = np.multiply(sinc_h, sinc_h, out=sinc_h)
        b *= 0.5  # (1 - cos t) / t^2
        c = np.multiply(t2, b, out=h2)
        np.subtract(1.0, c, out=c)  # cos t
        return a, b, c
    one = dtype.type(1.0)
    t = np.sqrt(t2, out=t2)
    h = t * dtype.type(0.5)
    s = np.sin(h)
    cos_h = np.cos(h, out=h)
    inv_t = np.add(t, np.finfo(dtype).tiny, out=t)  # t unchanged unless t = 0 (3x cheaper than a maximum)
    np.divide(one, inv_t, out=inv_t)
    st = np.multiply(s, inv_t, out=inv_t)  # sin(t/2) / t
    a = st * cos_h
    a += a  # sin(t) / t
    b = st * st
    b += b  # (1 - cos t) / t^2
    c = np.multiply(s, s, out=s)
    c *= dtype.type(-2.0)
    c += one  # cos t
    return a, b, c


def _horner(x, coefficients):
    """``sum_i coefficients[i] x^i`` elementwise, in a new array (Horner's rule, in place)."""
    p = np.multiply(x, coefficients[-1])
    p += coefficients[-2]
    for c in coefficients[-3::-1]:
        p *= x
        p += c
    return p


def polar(T, tol=1e-13, max_iter=30):
    """Polar decomposition ``T = R S``, ``(n, 3, 3) -> R, S`` (``S`` symmetric).

    Scaled Newton iteration ``X <- (g X + X^-T / g) / 2`` (Higham) for the matrices with
    ``det T > 0``, vectorised over the 9 entries as separate arrays (numpy's batched
    3x3 kernels are slower); the SVD for the rest. Where ``U V^T`` of the SVD is a
    reflection, the direction of the smallest singular value is flipped, so ``R`` is a
    rotation and ``S`` takes the negative eigenvalue (the reference algorithm's rule).
    """
    T = np.asarray(T, dtype=np.float64)
    n = len(T)
    X = T.reshape(n, 9).T.copy()  # (9, n): entry 3r + c of every matrix
    det = _det(X)
    frob2 = np.einsum("kn,kn->n", X, X)
    newton = det > 1e-9 * frob2**1.5
    X = X[:, newton]
    for _ in range(max_iter):
        cof = _cofactors(X)
        inv_t = cof / _det(X)
        g = np.sqrt(np.sqrt(np.einsum("kn,kn->n", inv_t, inv_t) / np.einsum("kn,kn->n", X, X)))
        X_new = 0.5 * (g * X + inv_t / g)
        step = np.abs(X_new - X).max(initial=0.0)
        X = X_new
        if step < tol:
            break
    R = np.empty_like(T)
    R[newton] = X.T.reshape(-1, 3, 3)
    rest = ~newton
    if rest.any():
        U, _, Vt = np.linalg.svd(T[rest])
        flip = np.linalg.det(U @ Vt) < 0
        U[flip, :, 2] *= -1.0
        R[rest] = U @ Vt
    S = np.swapaxes(R, 1, 2) @ T
    return R, 0.5 * (S + np.swapaxes(S, 1, 2))


def cofactors(T):
    """Cofactor matrices ``det(T) T^-T`` of ``(..., 3, 3)`` matrices (they carry normals)."""
    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 9).T
    return _cofactors(flat).T.reshape(T.shape)


def _cofactors(X):
    """Cofactor matrices of 3x3 matrices stored as ``(9, n)`` entries: ``X^-T = cof/det``."""
    a, b, c, d, e, f, g, h, i = X
    return np.stack(
        [e * i - f * h, f * g - d * i, d * h - e * g,
         c * h - b * i, a * i - c * g, b * g - a * h,
         b * f - c * e, c * d - a * f, a * e - b * d]
    )  # fmt: skip


def _det(X):
    """Determinants of 3x3 matrices stored as ``(9, n)`` entries."""
    a, b, c, d, e, f, g, h, i = X
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
