"""ACAP features: as-consistent-as-possible deformation encoding (Gao et al.).

Per vertex of a reference mesh, 9 numbers describe how its one-ring deforms:
``[K01, K02, K12, S00, S01, S02, S11, S12, S22]``, where ``K = log R`` is the skew
matrix of the rotation and ``S`` the symmetric stretch of the polar decomposition
``T = R S`` of the vertex's deformation gradient ``T``. The identity is
``[0, 0, 0, 1, 0, 0, 1, 0, 1]``.

- :func:`encode` follows the authors' algorithm: one-ring weighted least squares
  ``min sum_j w_ij |T e_ij - e'_ij|^2`` with ``w_ij = sqrt(sexp(c_ij))``, an extra row
  for the vertex normal (unit face normals averaged), an SVD polar
  decomposition with a reflection fix, and a rotation log made consistent across
  neighbours (:func:`consistent_log`). With ``encoding="exact"`` the fits are
  corrected, by the least change relative to themselves, so that the decode gives the
  mesh back (:meth:`ACAPReference.closed_gradients`); with ``"bounded"`` (what
  ``acapkit preprocess`` writes) by as much of that change as brings the decode within
  :data:`ROUND_TRIP_TOLERANCE` (:meth:`ACAPReference.bounded_gradients`).
- :func:`decode` rebuilds positions from features: Rodrigues, ``T = R S``, and one
  cotangent-Laplacian solve whose factorisation depends only on the reference mesh and
  is cached (:class:`ACAPReference`).
"""

import atexit
import functools
import hashlib
import math
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import breadth_first_order, dijkstra

from acapkit.errors import InputError
from acapkit.geometry import cube, rotations, topology

N_CHANNELS = 9
#: Right-hand sides per SuperLU solve (see :meth:`ACAPReference.solve_pinned`).
SOLVE_COLUMNS = 4
IDENTITY_FEATURE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
#: Scale of the extra normal row, times the mean one-ring edge length (authors' value).
NORMAL_ROW_SCALE = 0.3
TWO_PI = 2.0 * np.pi
#: The largest round trip, over the bounding-box diagonal, that ``encode(...,
#: encoding="bounded")`` leaves where it can correct (and a tenth of it on average): half
#: of what a registered part may lose (5e-3 at worst, 5e-4 on average).
ROUND_TRIP_TOLERANCE = 2.5e-3
#: :func:`encode`'s choices of gradients: the authors' fits, bounded, exact.
ENCODINGS = ("reference", "bounded", "exact")


def sexp(x):
    """The authors' soft exponential of cotangent weights, elementwise.

    ``e^x`` for ``x <= 0``, ``1 + x`` otherwise; NaN or values above 1e5 (degenerate
    triangles) become 1.
    """
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.where(x <= 0, np.exp(np.minimum(x, 0.0)), 1.0 + x)
    return np.where(np.isnan(x) | (x > 1e5), 1.0, out)


class ACAPReference:
    """Everything about a reference mesh that encode and decode reuse.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Raises
    ------
    InputError
      Degenerate (zero-area) triangles or a disconnected mesh (decode needs one piece).
    """

    def __init__(self, vertices, faces, source="reference"):
        self.vertices, self.faces = topology.check_mesh(vertices, faces, source)
        n = len(self.vertices)
        areas = topology.face_areas(self.vertices, self.faces)
        degenerate = areas <= 1e-14 * max(np.ptp(self.vertices, axis=0).max(), 1e-300) ** 2
        if degenerate.any():
            raise InputError(source, f"{int(degenerate.sum())} degenerate (zero-area) triangles")
        used = np.zeros(n, dtype=bool)
        used[self.faces.ravel()] = True
        if not used.all():
            raise InputError(source, f"{int((~used).sum())} vertices belong to no triangle")
        self.edges, self.cot = topology.cotangent_weights(self.vertices, self.faces)
        # Directed edges: every undirected edge once from each end (i -> j).
        i, j = self.edges[:, 0], self.edges[:, 1]
        self.src = np.concatenate([i, j])
        self.dst = np.concatenate([j, i])
        n_dir = len(self.src)
        # gather[v, e] = 1 when directed edge e starts at v: sums over one-rings.
        self.gather = sp.csr_matrix((np.ones(n_dir), (self.src, np.arange(n_dir))), shape=(n, n_dir))
        self.degree = np.asarray(self.gather.sum(axis=1)).ravel()
        self.face_incidence = topology.vertex_face_incidence(self.faces, n)
        m = len(self.edges)
        self.edge_incidence = sp.csr_matrix(
            (np.ones(2 * m), (np.concatenate([i, j]), np.tile(np.arange(m), 2))), shape=(n, m)
        )
        # w_ij weighs the squared residual of edge ij (the reference scales its rows by sqrt w)
        weight = np.sqrt(sexp(np.concatenate([self.cot, self.cot])))
        e = self.vertices[self.src] - self.vertices[self.dst]
        self.normal_rows = self._normal_rows(self.vertices)
        moment = (self.gather @ np.einsum("e,ei,ej->eij", weight, e, e).reshape(n_dir, 9)).reshape(n, 3, 3)
        moment += np.einsum("ni,nj->nij", self.normal_rows, self.normal_rows)
        self.moment_inv = np.linalg.inv(moment)
        self.encode_operator = one_ring_operator(self.src, self.dst, weight[:, None] * e, n).T.tocsr()

    def _normal_rows(self, vertices):
        """Vertex normals scaled by 0.3 x the mean one-ring edge length, ``(n, 3)``."""
        v = vertices[self.faces]
        fn = topology.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        fn /= np.maximum(np.sqrt(np.einsum("ij,ij->i", fn, fn)), 1e-300)[:, None]
        normals = self.face_incidence @ fn  # unit face normals summed (OpenMesh's rule)
        normals /= np.maximum(np.sqrt(np.einsum("ij,ij->i", normals, normals)), 1e-300)[:, None]
        e = vertices[self.edges[:, 0]] - vertices[self.edges[:, 1]]
        mean_length = (self.edge_incidence @ np.sqrt(np.einsum("ij,ij->i", e, e))) / self.degree
        return normals * (NORMAL_ROW_SCALE * mean_length)[:, None]

    # -- encode -------------------------------------------------------------------------
    def deformation_gradients(self, deformed):
        """Least-squares deformation gradient of every one-ring, ``(n, 3, 3)``.

        ``T_i = (sum_j w_ij e'_ij e_ij^T + n'_i n_i^T) (sum_j w_ij e_ij e_ij^T + n_i n_i^T)^-1``;
        the first sum is linear in the deformed positions, a precomputed sparse map.
        """
        n = len(self.vertices)
        cross = (self.encode_operator @ deformed.reshape(-1)).reshape(n, 3, 3)
        cross += np.einsum("ni,nj->nij", self._normal_rows(deformed), self.normal_rows)
        return cross @ self.moment_inv

    def closed_gradients(self, deformed, T, reweights=2):
        """``T`` corrected so that decoding it gives back ``deformed`` exactly, ``(n, 3, 3)``.

        The one-ring fits of :meth:`deformation_gradients` are not the gradient field of
        any mesh where a one-ring does not deform affinely (a crease through it): decode's
        right-hand sides ``b(T)`` then differ from ``L deformed``, and the decoded mesh by
        up to about an edge length. Here every gradient is changed relative to itself,
        ``T_i <- (I + E_i) T_i``, by the least ``sum_i w_i |E_i|^2`` that makes
        ``b(T) = L deformed`` (:meth:`_closing_correction`). Relative, so that thin parts'
        small stretches are not overturned (a plain least-norm ``T + E`` turned 100
        gradients of a registered L-bracket inside out, this 2). Where a correction still
        turns a gradient inside out (``det(I + E_i) <= 0``), the weights of the vertices
        near it grow tenfold and it is solved again, at most ``reweights`` times, and the
        correction that turns the fewest is kept (the L-bracket: none after one
        reweighting; SynChair's parts: 72 vertices a part with none, 57 with two, at 78
        and 174 ms a part). The decode is exact either way; a turned gradient is a
        vertex whose feature is a reflection, which the decode's edge averages need at
        some creases. Where the system cannot be solved (a gradient of rank below 3),
        ``T`` comes back unchanged: the round trip then shows what the fits carry.
        """
        tries = self._reweighted_corrections(deformed, T, reweights)
        best = min(tries, key=lambda e_turned: e_turned[1].sum(), default=None)  # the first of the fewest
        return T if best is None else T + best[0] @ T

    def bounded_gradients(self, deformed, T, tolerance=ROUND_TRIP_TOLERANCE, reweights=4):
        """``T`` corrected just far enough that decoding it lies within ``tolerance`` of
        ``deformed``, ``(n, 3, 3)``.

        The round trip (vertex distances over the bounding-box diagonal) of the fits ``T``
        is measured first; where its maximum is within ``tolerance`` and its mean within
        ``tolerance / 10``, ``T`` comes back unchanged (the authors' features: every
        similarity, most smooth parts). Otherwise the least relative correction ``E`` that
        closes the decode (:meth:`_closing_correction`, as in :meth:`closed_gradients`) is
        applied in the fraction ``a`` that is needed, ``T <- (I + a E) T``: decode's
        right-hand sides are linear in ``T``, so that decode is ``(1 - a) decode(T) + a
        deformed`` and its round trip ``(1 - a)`` times the fits'. That fraction of the
        least correction is the least correction that closes that fraction of the gap.

        Where it would turn a gradient inside out (``det(I + a E_i) <= 0`` where
        ``det T_i > 0``: a new reflected feature), the weights of the vertices near it grow
        tenfold and it is solved again, at most ``reweights`` times; if every try turns
        one, the largest share of the last correction that turns none is applied (to
        1/1000; none, where even that turns one), and the round trip shows what is left:
        the T soup's inner corners keep 3.9e-3 of the fits' 1.5e-2.
        """
        errors = self.round_trip_of_gradients(deformed, T)
        scale = max(errors.max() / tolerance, errors.mean() / (0.1 * tolerance))
        if not scale > 1.0:
            return T
        fraction = 1.0 - 1.0 / scale
        positive = _det(T.reshape(-1, 9).T) > 0
        E = None
        for E, turned in self._reweighted_corrections(deformed, T, reweights, fraction, positive):
            if not turned.any():
                return T + E @ T
        if E is None:  # the system cannot be solved
            return T
        low, high = 0.0, 1.0  # every try turns one: the largest share of the last that turns none
        for _ in range(10):
            mid = 0.5 * (low + high)
            turns = (positive & (_det((np.eye(3) + mid * E).reshape(-1, 9).T) <= 0)).any()
            low, high = (low, mid) if turns else (mid, high)
        return T + low * E @ T

    def _reweighted_corrections(self, deformed, T, reweights, fraction=1.0, where=None):
        """The tries of :meth:`closed_gradients` and :meth:`bounded_gradients`: pairs of
        ``fraction`` times the relative correction of :meth:`_closing_correction` ``(n, 3,
        3)`` and the ``(n,)`` mask of the gradients (among ``where``, default all) it turns
        inside out, ``det(I + E_i) <= 0``. After a try that turns one, the weights of the
        vertices (among ``where``) with ``det(I + E_i) <= 0.2`` grow tenfold for the next,
        at most ``reweights`` times; none once a try turns none, or where the system
        cannot be solved (a gradient of rank below 3)."""
        where = np.ones(len(self.vertices), dtype=bool) if where is None else where
        weight = np.ones(len(self.vertices))
        for _ in range(reweights + 1):
            try:
                E = fraction * self._closing_correction(deformed, T, weight)
            except ValueError:  # the system is not positive definite
                return
            if not np.isfinite(E).all():
                return
            kept = _det((np.eye(3) + E).reshape(-1, 9).T)
            turned = where & (kept <= 0)
            yield E, turned
            if not turned.any():
                return
            weight[where & (kept <= 0.2)] *= 10.0

    def round_trip_of_gradients(self, deformed, T):
        """Vertex distances ``(n,)`` between ``deformed`` and the decode of gradients ``T``
        ``(n, 3, 3)`` about the same centre, over ``deformed``'s bounding-box diagonal."""
        p = self.solve(self.rhs(T[None]))
        p += deformed.mean(axis=0) - p.mean(axis=0)
        return np.linalg.norm(p - deformed, axis=1) / np.linalg.norm(np.ptp(deformed, axis=0))

    def _closing_correction(self, deformed, T, weight):
        """The relative corrections ``E`` ``(n, 3, 3)`` of :meth:`closed_gradients`.

        ``b_i[x] = sum_j sum_y d_y(i, j) T_j[x, y]``; with ``dT_j = E_j T_j`` the map of
        ``E_j[x, z]`` to ``b_i[x]`` is ``M'[i, (z, j)] = sum_y d_y(i, j) T_j[z, y]``, the
        same for every coordinate ``x``: per coordinate the least-norm solution of
        ``M' e = L x - b(T)`` is ``e = W^-1 M'^T y`` with ``(M' W^-1 M'^T) y = L x - b(T)``,
        a 2-ring sparse system, factorised once for the three coordinates (about 0.07 s
        for the template). Vertex 0 is pinned: the residual sums to zero.
        """
        n = len(self.vertices)
        rows, cols, d = self._rhs_pattern
        values = np.einsum("ey,ezy->ze", d, T[cols]) / np.sqrt(weight[cols])
        Mp = sp.csr_matrix((values.ravel(), (np.tile(rows, 3), (np.arange(3)[:, None] * n + cols).ravel())), (n, 3 * n))
        residual = self.laplacian @ deformed - self.rhs(T[None])  # (n, 3)
        y = np.zeros((n, 3))
        y[1:] = _solve_spd((Mp @ Mp.T)[1:, 1:], residual[1:])
        return (Mp.T @ y).reshape(3, n, 3).transpose(1, 2, 0) / np.sqrt(weight)[:, None, None]

    @functools.cached_property
    def _rhs_pattern(self):
        """Entries of decode's right-hand side map: rows, columns and ``(e, 3)`` values
        ``d_y(i, j)`` with ``b_i[x] = sum_j sum_y d_y(i, j) T_j[x, y]``: ``D_y[i, j] =
        c_ij/2 (p_i - p_j)_y`` on the directed edges, their row sums on the diagonal
        (:attr:`rhs_blocks`' three blocks on one pattern)."""
        n = len(self.vertices)
        e = self.vertices[self.src] - self.vertices[self.dst]
        d = 0.5 * np.concatenate([self.cot, self.cot])[:, None] * e
        diagonal = np.stack([np.bincount(self.src, d[:, y], minlength=n) for y in range(3)], axis=1)
        return (
            np.concatenate([self.src, np.arange(n)]),
            np.concatenate([self.dst, np.arange(n)]),
            np.concatenate([d, diagonal]),
        )

    # -- decode -------------------------------------------------------------------------
    @functools.cached_property
    def laplacian(self):
        """Cotangent Laplacian ``(n, n)`` CSR of the reference mesh."""
        return topology.laplacian(self.edges, self.cot, len(self.vertices))

    @functools.cached_property
    def rhs_operator(self):
        """Sparse ``(3n, 9n)`` map of stacked gradients ``T`` to the right-hand sides ``b``."""
        e = self.vertices[self.src] - self.vertices[self.dst]
        half_cot = 0.5 * np.concatenate([self.cot, self.cot])
        return one_ring_operator(self.src, self.dst, half_cot[:, None] * e, len(self.vertices))

    @functools.cached_property
    def rhs_blocks(self):
        """Sparse ``(n, 3n)`` map of gradient entries to right-hand sides, for many parts.

        ``b_i[x] = sum_y sum_j M_y[i, j] T_j[x, y]`` with ``M_y = D_y + diag(sum_j D_y[i, j])``
        and ``D_y[i, j] = c_ij/2 (p_i - p_j)_y``: the same ``b`` as :attr:`rhs_operator`,
        with the three ``M_y`` side by side, so one product serves every coordinate of
        every part (the columns), and entries where the cotangent weight or the edge
        component vanishes (the template's quad diagonals, its axis-aligned edges) are
        dropped: 24k entries for the template against 340k.
        """
        n = len(self.vertices)
        rows, cols, d = self._rhs_pattern
        M = sp.hstack([sp.csr_matrix((d[:, y], (rows, cols)), shape=(n, n)) for y in range(3)]).tocsr()
        M.eliminate_zeros()
        M.sort_indices()
        return M

    @functools.cached_property
    def rhs_by_vertex(self):
        """Sparse ``(3n, 9n)`` map of gradient entries to right-hand sides, rows by vertex.

        Columns ``(x, y, v)``: entry ``T[x, y]`` of vertex ``v`` (:func:`gradient_entries`'s
        layout); rows ``(v, x)``. It is :attr:`rhs_blocks` once per coordinate ``x``
        (``kron(I_3, M)``, 71k entries for the template), rows interleaved, so that with
        the parts as the columns of the right operand the product comes out as the
        solve's ``(n, 3 k)`` right-hand sides, columns ``(x, part)``, without a transpose.
        """
        n = len(self.vertices)
        K = sp.kron(sp.identity(3), self.rhs_blocks, format="csr")
        order = (np.arange(3)[None, :] * n + np.arange(n)[:, None]).ravel()  # row (v, x) <- x n + v
        K = K[order]
        K.sort_indices()
        return K

    def rhs_by_vertex_as(self, dtype):
        """:attr:`rhs_by_vertex` in ``dtype`` (float32 or float64), cached."""
        dtype = np.dtype(dtype)
        cache = self.__dict__.setdefault("_rhs_by_dtype", {})
        if dtype not in cache:
            cache[dtype] = self.rhs_by_vertex.astype(dtype)
        return cache[dtype]

    @functools.cached_property
    def solver(self):
        """Sparse LU of the Laplacian with vertex 0 pinned (translation fixed), built once."""
        self._check_connected()
        reduced = self.laplacian[1:, 1:].tocsc()
        # symmetric minimum-degree ordering: 4x less fill than the default COLAMD here
        return spla.splu(
            reduced, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )

    @functools.cached_property
    def cholesky(self):
        """Supernodal sparse Cholesky of the pinned Laplacian (``cholespy``, CHOLMOD inside),
        built once; ``None`` where cholespy is not installed (SuperLU is used instead)."""
        try:
            import cholespy
        except ImportError:  # pragma: no cover - a hard dependency, but decode works without it
            return None
        self._check_connected()
        if not _FACTORED:
            atexit.register(_free_factors)
        _FACTORED.add(self)
        return _cholespy_factor(cholespy, self.laplacian[1:, 1:])

    def _check_connected(self):
        n_components, _ = sp.csgraph.connected_components(self.laplacian != 0, directed=False)
        if n_components != 1:
            raise InputError("reference", f"mesh has {n_components} pieces; decode needs one")

    def factor_nbytes(self):
        """Memory of the cached SuperLU factorisation (L and U factors), in bytes."""
        lu = self.solver
        return sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in (lu.L, lu.U))

    def rhs(self, T):
        """Right-hand sides ``b_i = sum_j (c_ij/2)(T_i + T_j)(p_i - p_j)``.

        Parameters
        ----------
        T : (k, n, 3, 3) float

        Returns
        -------
        b : (n, 3 k) float   column ``3 s + c`` is coordinate c of part s
        """
        k, n = T.shape[:2]
        b = self.rhs_operator @ T.reshape(k, 9 * n).T  # (3n, k)
        return b.reshape(n, 3, k).transpose(0, 2, 1).reshape(n, 3 * k)

    def solve(self, b):
        """Solve ``L p = b`` with vertex 0 at the origin: ``(n, c) -> (n, c)``."""
        p = np.zeros_like(b)
        p[1:] = self.solve_pinned(b[1:])
        return p

    def solve_pinned(self, b, backend="auto", out=None):
        """Solve the pinned system (rows and columns 1..n-1): ``(n-1, c) -> (n-1, c)`` float64.

        ``backend``: ``"cholesky"`` (:attr:`cholesky`, every column in one call),
        ``"superlu"`` (:attr:`solver`, a few columns per call: SuperLU's multi-column
        solve slows down sharply past 4) or ``"auto"`` (Cholesky where installed).
        ``out``: a C-contiguous float64 ``(n-1, c)`` array to write the solution into.
        """
        b = np.ascontiguousarray(b, dtype=np.float64)
        if out is None:
            out = np.empty_like(b)
        chol = self.cholesky if backend in ("auto", "cholesky") else None
        if backend == "cholesky" and chol is None:
            raise RuntimeError("cholespy is not installed (pip install cholespy)")
        if chol is not None:
            chol.solve(b, out)
            return out
        for lo in range(0, b.shape[1], SOLVE_COLUMNS):
            out[:, lo : lo + SOLVE_COLUMNS] = self.solver.solve(np.asfortranarray(b[:, lo : lo + SOLVE_COLUMNS]))
        return out

    def decode_columns(self, features):
        """Decoded positions of ``(k, n, 9)`` features as columns, vertex 0 at the origin.

        The batched path of :func:`decode`: ``T`` with the parts innermost
        (:func:`batch_gradient_entries`), one product with :attr:`rhs_by_vertex` gives the
        right-hand sides in the solve's layout and one solve serves all ``3 k`` columns.
        ``T = R S`` and the right-hand sides are computed in :func:`work_dtype` of the
        features (float32 for float32 features), the solve in float64.

        Returns
        -------
        p : (n, 3 k) float64   column ``k x + s`` is coordinate ``x`` of part ``s``
        """
        k, n = features.shape[:2]
        T = batch_gradient_entries(features)  # (3, 3, n, k)
        b = self.rhs_by_vertex_as(T.dtype) @ T.reshape(9 * n, k)  # rows (v, x), columns s
        p = np.empty((n, 3 * k))
        p[0] = 0.0
        self.solve_pinned(b.reshape(n, 3 * k)[1:], out=p[1:])
        return p


#: References holding a Cholesky factor (freed at exit: nanobind, under cholespy, warns of
#: "leaked functions" when its objects outlive the interpreter's teardown).
_FACTORED = weakref.WeakSet()


def _free_factors():
    for ref in list(_FACTORED):
        ref.__dict__.pop("cholesky", None)


def _cholespy_factor(cholespy, A):
    """cholespy's supernodal Cholesky factor of a sparse symmetric positive definite ``A``."""
    A = A.tocsr()
    A.sort_indices()
    ip, ix = A.indptr.astype(np.int32), A.indices.astype(np.int32)
    return cholespy.CholeskySolverD(A.shape[0], ip, ix, A.data.astype(np.float64), cholespy.MatrixType.CSR)


def _solve_spd(A, b):
    """Solve a sparse symmetric positive definite system ``A x = b`` (``b`` ``(n, c)``):
    a supernodal Cholesky (cholespy) where installed, SuperLU otherwise."""
    b = np.ascontiguousarray(b, dtype=np.float64)
    try:
        import cholespy
    except ImportError:  # pragma: no cover - a hard dependency
        return spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A").solve(b)
    x = np.empty_like(b)
    _cholespy_factor(cholespy, A).solve(b, x)
    return x


def one_ring_operator(src, dst, d, n):
    """Sparse ``(3n, 9n)`` map ``X -> y`` with ``y_i = sum_{i->j} (X_i + X_j) d_ij``.

    ``X`` stacks per-vertex 3x3 matrices (row-major, 9 numbers per vertex) and
    ``d : (e, 3)`` holds a vector per directed edge, antisymmetric (``d_ji = -d_ij``).
    This is the decode right-hand side for ``d = c_ij/2 e_ij``; for ``d = w_ij e_ij`` its
    transpose maps positions ``x`` to the cross moments ``sum_j (x_i - x_j) d_ij^T``.
    """
    x = np.arange(3)[None, :, None]  # component of y
    y = np.arange(3)[None, None, :]  # contracted component
    rows = np.broadcast_to(3 * src[:, None, None] + x, (len(src), 3, 3)).ravel()
    cols_i = (9 * src[:, None, None] + 3 * x + y).ravel()
    cols_j = (9 * dst[:, None, None] + 3 * x + y).ravel()
    vals = np.broadcast_to(d[:, None, :], (len(src), 3, 3)).ravel()
    return sp.csr_matrix(
        (np.concatenate([vals, vals]), (np.concatenate([rows, rows]), np.concatenate([cols_i, cols_j]))),
        shape=(3 * n, 9 * n),
    )


_REFERENCES = {}


def reference_for(vertices, faces):
    """The :class:`ACAPReference` of a mesh, cached (the template's is built once).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    """
    template = _box_reference()
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.shape == template.vertices.shape and f.shape == template.faces.shape:
        if np.array_equal(f, template.faces) and np.array_equal(v, template.vertices):
            return template
    key = hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()
    if key not in _REFERENCES:
        if len(_REFERENCES) >= 8:
            _REFERENCES.clear()
        _REFERENCES[key] = ACAPReference(v, f)
    return _REFERENCES[key]


# -- rotation log consistency ---------------------------------------------------------------
def _lattice_choice(axis, theta, target):
    """Per vertex, the log ``axis (theta + 2 pi k)`` closest to ``target``, ``(n, 3)``."""
    t = np.einsum("ni,ni->n", axis, target)
    k = np.round((t - theta) / TWO_PI)
    return axis * (theta + TWO_PI * k)[:, None]


def greedy_log(axis, theta, edges, root=None):
    """Rotation logs chosen by greedy propagation from a root (the authors' scheme).

    Breadth-first from ``root`` (default: the smallest rotation), each vertex takes the
    log of its rotation closest to its BFS parent's log. Vertices unreachable from the
    root start their own propagation at their smallest rotation.

    Parameters
    ----------
    axis : (n, 3) float    unit rotation axes
    theta : (n,) float     principal angles in [0, pi]
    edges : (e, 2) int
    root : int, optional

    Returns
    -------
    omega : (n, 3) float   rotation vectors; ``exp(skew(omega[i]))`` is unchanged
    """
    graph = _LogGraph.of(edges, len(theta))
    # omega_v = axis_v t_v with t_v in theta_v + 2 pi Z; the parent's log projected on
    # axis_v is (axis_v . axis_p) t_p, so only the scalars t need propagating. Arrays are
    # put in BFS order, which makes every depth level a contiguous slice.
    t = np.asarray(theta, dtype=np.float64).copy()
    done = np.zeros(len(theta), dtype=bool)
    starts = np.argsort(theta, kind="stable")
    if root is not None:
        starts = np.concatenate([[int(root)], starts])
    for start in starts:
        if done[start]:
            continue
        order, parent_pos, bounds = graph.bfs(int(start))
        cos = np.einsum("ni,ni->n", axis[order], axis[order[parent_pos]])
        th = t[order]
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            target = cos[lo:hi] * th[parent_pos[lo:hi]]
            th[lo:hi] += TWO_PI * np.round((target - th[lo:hi]) / TWO_PI)
        t[order] = th
        done[order] = True
    return axis * t[:, None]


def consistent_log(axis, theta, edges, max_sweeps=200):
    """Rotation logs as consistent as possible across the mesh.

    Two starts, the greedy propagation from the smallest rotation (:func:`greedy_log`)
    and the principal logs, are each refined by exact coordinate descent on the
    roughness ``sum_edges |omega_i - omega_j|^2`` over every vertex's choices
    ``axis_i (theta_i + 2 pi k)`` (:func:`refine_log`); the smoother result wins. Each
    step can only lower the roughness, so the result is never rougher than either
    start: greedy propagation breaks where rotation axes swing (angles near
    ``2 pi k``), and there the principal logs are sometimes the better start.

    Parameters and returns as :func:`greedy_log`.
    """
    best, best_roughness = None, np.inf
    greedy, principal = greedy_log(axis, theta, edges), axis * theta[:, None]
    starts = (greedy,) if np.array_equal(greedy, principal) else (greedy, principal)
    for start in starts:  # (parts that rotate less than pi everywhere have one start)
        omega = refine_log(axis, theta, edges, start, max_sweeps)
        r = roughness(omega, edges)
        if r < best_roughness - 1e-9:
            best, best_roughness = omega, r
    return best


def refine_log(axis, theta, edges, omega, max_sweeps=200):
    """Coordinate descent of the log roughness from ``omega`` (see :func:`consistent_log`).

    One colour class of a proper graph colouring is updated at a time (its vertices
    share no edge, so each update is exact), until no choice changes.
    """
    omega = np.array(omega, dtype=np.float64)
    graph = _LogGraph.of(edges, len(theta))
    for _ in range(max_sweeps):
        changed = 0
        for cls, rows, degree in graph.colour_classes:
            target = (rows @ omega) / degree[:, None]
            new = _lattice_choice(axis[cls], theta[cls], target)
            moved = np.abs(new - omega[cls]).max(axis=1) > 1e-9
            changed += int(moved.sum())
            omega[cls[moved]] = new[moved]
        if changed == 0:
            break
    return omega


def roughness(omega, edges):
    """``sum over edges |omega_i - omega_j|^2`` of a rotation-log field."""
    d = omega[edges[:, 0]] - omega[edges[:, 1]]
    return float(np.einsum("ij,ij->", d, d))


class _LogGraph:
    """Graph structures that log consistency reuses for every part on one mesh."""

    _cache = {}

    @classmethod
    def of(cls, edges, n):
        edges = np.ascontiguousarray(edges, dtype=np.int64)
        key = (hashlib.sha1(edges.tobytes()).hexdigest(), n)
        if key not in cls._cache:
            if len(cls._cache) > 8:
                cls._cache.clear()
            cls._cache[key] = cls(edges, n)
        return cls._cache[key]

    def __init__(self, edges, n):
        self.adjacency = topology.adjacency(edges, n)
        self._levels = {}

    def bfs(self, root):
        """Breadth-first order from ``root`` (its component only).

        Returns
        -------
        order : (k,) int         vertices by depth, ``order[0] == root``
        parent_pos : (k,) int    position in ``order`` of each vertex's BFS parent
        bounds : (d + 1,) int    ``order[bounds[i]:bounds[i+1]]`` is depth ``i + 1``
        """
        if root not in self._levels:
            order, pred = breadth_first_order(self.adjacency, root, directed=False)
            depth = dijkstra(self.adjacency, indices=root, unweighted=True)[order].astype(np.int64)
            position = np.empty(self.adjacency.shape[0], dtype=np.int64)
            position[order] = np.arange(len(order))
            parent_pos = np.where(pred[order] >= 0, position[np.maximum(pred[order], 0)], 0)
            # BFS order is sorted by depth: cut where the depth steps up
            bounds = np.concatenate([np.flatnonzero(np.diff(depth)) + 1, [len(order)]])
            if len(self._levels) > 64:
                self._levels.clear()
            self._levels[root] = (order, parent_pos, bounds)
        return self._levels[root]

    @functools.cached_property
    def colour_classes(self):
        """Greedy proper colouring: per colour (vertices, their adjacency rows, degrees)."""
        g = self.adjacency
        n = g.shape[0]
        colour = -np.ones(n, dtype=np.int64)
        for v in range(n):  # once per mesh; a few ms for the template
            nb = colour[g.indices[g.indptr[v] : g.indptr[v + 1]]]
            taken = set(nb[nb >= 0].tolist())
            c = 0
            while c in taken:
                c += 1
            colour[v] = c
        classes = []
        for c in range(colour.max() + 1):
            cls = np.flatnonzero(colour == c)
            rows = g[cls]
            classes.append((cls, rows, np.maximum(np.asarray(rows.sum(axis=1)).ravel(), 1.0)))
        return classes


# -- features <-> matrices ------------------------------------------------------------------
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


# -- public API ---------------------------------------------------------------------------
def encode(reference_vertices, faces, deformed_vertices, consistency="global", encoding="reference",
           tolerance=ROUND_TRIP_TOLERANCE):
    """ACAP features of a deformed mesh relative to a reference with the same faces.

    Parameters
    ----------
    reference_vertices : (n, 3) float
    faces : (m, 3) int
    deformed_vertices : (n, 3) float
    consistency : {"global", "greedy", "none"}
      How rotation logs are chosen: :func:`consistent_log` (default),
      :func:`greedy_log` rooted at the smallest rotation, or principal logs.
    encoding : {"reference", "bounded", "exact"}
      ``"reference"`` (default): the authors' one-ring fits, whose decode is off by up to
      about an edge length at sharp creases (1.2e-2 of the diagonal on an L-shaped part).
      ``"bounded"``: those fits corrected just far enough to decode within ``tolerance``
      (:meth:`ACAPReference.bounded_gradients`; what ``acapkit preprocess`` writes).
      ``"exact"``: corrected to decode back to ``deformed_vertices`` to 1e-12
      (:meth:`ACAPReference.closed_gradients`).
    tolerance : float
      For ``"bounded"``: the largest round trip over the bounding-box diagonal (a tenth
      of it on average).

    Returns
    -------
    features : (n, 9) float
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, not {encoding!r}")
    ref = reference_for(reference_vertices, faces)
    deformed = np.asarray(deformed_vertices, dtype=np.float64)
    if deformed.shape != ref.vertices.shape:
        raise InputError(
            "deformed", f"has {deformed.shape[0]} vertices, the reference has {len(ref.vertices)}"
        )
    if not np.isfinite(deformed).all():
        bad = int((~np.isfinite(deformed).all(axis=1)).sum())
        raise InputError("deformed", f"{bad} vertices have NaN or infinite coordinates")
    T = ref.deformation_gradients(deformed)
    if encoding == "exact":
        T = ref.closed_gradients(deformed, T)
    elif encoding == "bounded":
        T = ref.bounded_gradients(deformed, T, tolerance)
    R, S = polar(T)
    axis, theta = rotations.matrix_to_axis_angle(R)
    if consistency == "global":
        omega = consistent_log(axis, theta, ref.edges)
    elif consistency == "greedy":
        omega = greedy_log(axis, theta, ref.edges)
    elif consistency == "none":
        omega = axis * theta[:, None]
    else:
        raise ValueError(f"unknown consistency {consistency!r}")
    return pack_features(omega, S)


def decode(features, reference=None, center=None, chunk=4, check_finite=True):
    """Vertex positions from ACAP features.

    Parameters
    ----------
    features : (n, 9) or (k, n, 9) float
      One part or a batch of parts on the same reference mesh. float32 (or float16)
      features are decoded with ``T = R S`` and the right-hand sides in float32 (within
      1e-7 of the diagonal of their float64 decode, the features' own precision; 1.3x
      faster), float64 ones in float64; the solve and the result are float64.
    reference : Template, ACAPReference or (vertices, faces), optional
      The mesh the features are relative to; default the template box.
    center : (3,) or (k, 3) float, optional
      Where to put each decoded part's vertex mean; default the reference's vertex mean
      (translation is not part of the features).
    chunk : int
      Parts decoded together (their ``3 chunk`` coordinates share one product and one
      Cholesky solve); small chunks keep the elementwise work in cache and bound memory
      on large batches (4-6 measured fastest here).
    check_finite : bool
      Raise :class:`~acapkit.errors.InputError` on NaN or infinite features (default);
      False lets them through to NaN vertices, for callers that check their own results
      (a training loss).

    Returns
    -------
    vertices : (n, 3) or (k, n, 3) float
    """
    ref = as_reference(reference)
    f = np.asarray(features)
    if not np.issubdtype(f.dtype, np.floating):
        f = f.astype(np.float64)
    single = f.ndim == 2
    f = f[None] if single else f
    n = len(ref.vertices)
    if f.ndim != 3 or f.shape[1:] != (n, N_CHANNELS):
        raise InputError("features", f"expected (k, {n}, 9) for this reference, got {np.shape(features)}")
    if center is None:
        centers = np.broadcast_to(ref.vertices.mean(axis=0), (len(f), 3))
    else:
        centers = np.broadcast_to(np.asarray(center, dtype=np.float64).reshape(-1, 3), (len(f), 3))
    out = np.empty((len(f), n, 3))
    mean = np.full(n, 1.0 / n)
    for lo in range(0, len(f), chunk):
        part = f[lo : lo + chunk]
        if check_finite and not np.isfinite(part).all():  # chunk by chunk, while it is in cache
            raise InputError("features", "contain NaN or infinite values")
        k = len(part)
        p = ref.decode_columns(part)  # (n, 3k): [vertex, (x, part)]
        shift = centers[lo : lo + k].T - (mean @ p).reshape(3, k)  # a BLAS product, not a strided mean
        np.add(p.reshape(n, 3, k).transpose(2, 0, 1), shift.T[:, None, :], out=out[lo : lo + k])
    return out[0] if single else out


def round_trip(features, vertices, reference=None):
    """How far the decode of ``features`` lies from ``vertices``: per-vertex distances over
    each mesh's bounding-box diagonal, decoded about the same centre.

    Parameters
    ----------
    features : (n, 9) or (k, n, 9) float
    vertices : (n, 3) or (k, n, 3) float   the meshes the features were encoded from

    Returns
    -------
    errors : (n,) or (k, n) float
    """
    x = np.asarray(vertices, dtype=np.float64)
    decoded = decode(features, reference=reference, center=x.mean(axis=-2))
    diagonal = np.linalg.norm(np.ptp(x, axis=-2), axis=-1)
    return np.linalg.norm(decoded - x, axis=-1) / np.asarray(diagonal)[..., None]


def as_reference(reference=None):
    """The :class:`ACAPReference` for a Template, an ACAPReference, ``(vertices, faces)``
    or ``None`` (the template box)."""
    if reference is None:
        return _box_reference()
    if isinstance(reference, ACAPReference):
        return reference
    if hasattr(reference, "acap"):  # a Template (acapkit.geometry.template builds on this module)
        return reference.acap
    vertices, faces = reference
    return reference_for(vertices, faces)


@functools.cache
def _box_reference():
    """The template box's :class:`ACAPReference`, built once per process (``Template.acap``
    of the template returns this same object)."""
    return ACAPReference(*cube.box_mesh(), source="template")
