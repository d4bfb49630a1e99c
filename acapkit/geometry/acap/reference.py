"""The reference mesh of an encoding: its one-ring fits, their bounded and exact corrections,
and the decode's cached factorisation (:class:`ACAPReference`, one per mesh, cached)."""

import atexit
import functools
import hashlib
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from acapkit.errors import InputError
from acapkit.geometry import cube, topology
from acapkit.geometry.acap.channels import _det, batch_gradient_entries

#: Right-hand sides per SuperLU solve (see :meth:`ACAPReference.solve_pinned`).
SOLVE_COLUMNS = 4


#: Scale of the extra normal row, times the mean one-ring edge length (authors' value).
NORMAL_ROW_SCALE = 0.3


#: The largest round trip, over the bounding-box diagonal, that ``encode(...,
#: encoding="bounded")`` leaves where it can correct (and a tenth of it on average): half
#: of what a registered part may lose (5e-3 at worst, 5e-4 on average).
ROUND_TRIP_TOLERANCE = 2.5e-3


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
        return spla.splu(reduced, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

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
