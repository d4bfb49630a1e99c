"""Non-rigid registration of the template box onto part meshes.

The template is placed into the part's oriented box, or, where the part is bent (a
curved slat, a torus segment), into that box bent along the part's centre curve, or,
where that curve leaves an arm of a branching part uncovered (a T) or the part has a
sharp concave edge (an L), into the box following the part's cross-sections along one of
its axes, and deformed onto the
part's surface by a Gauss-Newton non-rigid ICP (in the spirit of
Zollhofer et al.):

- data terms: every template vertex is pulled to the tangent plane of its nearest target
  sample (point-to-plane), and a subset of target samples pulls its nearest template
  vertex (point-to-point), so thin protrusions and concave corners get covered;
- a local regulariser about the placed template, with a per-vertex linear map
  re-estimated each iteration and a weight that decays geometrically: by default the
  one-ring's own least-squares deformation gradient (it penalises a gradient that
  changes between neighbours, not a uniform shrink, so the box's faces compress onto
  narrow strips instead of buckling into pleats), or its rotation (ARAP);
- one sparse linear solve per iteration (the three coordinates share the matrix).

Where the result still folds, the fit is redone with steps that fold nothing new: the
last level from its start, then, if needed, the template straight from the start
placement. A flat sheet whose outline is star-shaped and not its box takes that fit
alone, from the box mapped onto the outline (:func:`_radial_placement`).

The target is sampled (area-weighted), so the cost does not grow with its triangle
count beyond the sampling itself; coordinates are normalised by the part's bounding-box
diagonal, so every weight is scale-free. The result keeps the template's vertex order
and faces: its ACAP features relative to the undeformed template describe the part.
"""

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from acapkit.errors import InputError
from acapkit.geometry import acap, rotations, topology
from acapkit.geometry import boxes as obb
from acapkit.geometry.cube import HALF_EXTENT
from acapkit.geometry.proximity import closest_points_on_triangles, points_to_mesh_distance
from acapkit.geometry.sampling import sample_surface
from acapkit.geometry.template import get_template


@dataclass(frozen=True)
class Options:
    """Registration settings (defaults tuned on the procedural benchmark parts).

    Attributes
    ----------
    levels : tuple of (segments, iterations, rigidity_start, rigidity_end)
      Coarse to fine: the template subdivided ``segments`` times per cube edge (30 is
      the template itself, and must come last), the Gauss-Newton iterations on it and
      its regulariser weight schedule (geometric). Each level starts from the previous one's
      result, interpolated.
    samples : int              target surface samples (point-to-plane targets)
    reverse_samples : int      of those, how many pull the template's closest point
    reverse_weight : float     weight of that pull (fades out over each level)
    min_facing : float         cosine below which a vertex ignores a sample facing away
    local_model : str          "affine" (the one-ring's deformation gradient) or "rigid"
                               (its rotation, ARAP): what the regulariser keeps
    bent_start : float         start from the box bent along the part's centre curve when
                               that start's distance to the part is below this fraction of
                               the straight box's and it covers the part (:data:`COVERAGE`);
                               where it is closer but does not (a T), or where the part has
                               a sharp concave edge (an L), the box following the part's
                               cross-sections is tried (:func:`_start`); 0: always the
                               straight box. Both already cover the part, so the reverse term
                               is off from them
    fold_free_refit : bool     where the result still folds after the untangle and the last
                               level's start does not, fit that level again from its start
                               with steps that fold nothing new (:func:`_fold_free_step`) and
                               keep whichever folds less
    fold_free_restart : tuple  (iterations, rigidity_start, rigidity_end): where the result
                               still folds after the refit, fit the template once more
                               straight from the start placement with fold-free steps, and
                               keep that if it folds less and lies no farther than twice
                               from the part; the same fit from the box mapped onto the
                               outline is all a flat part gets where its outline is
                               star-shaped and not its box; () turns both off
    sharp_edges : tuple        (angle, weight): in that restart (not for flat parts), points on
                               the part's edges whose faces turn by more than ``angle``
                               degrees pull their nearest template vertex where the template
                               is more than two sample spacings away (the L's outer corner);
                               () turns it off
    min_thickness : float      the registration box's smallest edge, as a fraction of its
                               largest: the template squashed thinner than about 3e-3 has
                               reflected ACAP features at its corners (det <= 0) before any
                               fitting, so flat parts are registered onto a box this thick
                               (their Chamfer distance is then about half of it)
    seed : int                 sampling seed (results are deterministic)
    report_samples : int       surface samples per side for the quality report
    """

    levels: tuple = ((15, 25, 2.0, 0.1), (30, 8, 0.3, 0.1))
    samples: int = 30000
    reverse_samples: int = 3000
    reverse_weight: float = 1.0
    min_facing: float = 0.3
    local_model: str = "affine"
    bent_start: float = 0.9
    fold_free_refit: bool = True
    fold_free_restart: tuple = (30, 2.0, 0.05)
    sharp_edges: tuple = (45.0, 0.3)
    min_thickness: float = 4e-3
    seed: int = 0
    report_samples: int = 10000


@dataclass
class Registration:
    """A registered template and how well it fits.

    Attributes
    ----------
    vertices : (5402, 3) float   the deformed template, in the part's coordinates
    box : Box                    the part's OBB the template started from
    report : dict                :func:`quality_report` plus cleaning and timing notes
    """

    vertices: np.ndarray
    box: obb.Box
    report: dict = field(default_factory=dict)


def clean_mesh(vertices, faces, source="part"):
    """Weld duplicated vertices and drop degenerate or non-finite faces, keeping the shape.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    vertices : (k, 3) float   only the vertices some kept face uses
    faces : (l, 3) int
    notes : dict              counts of what was welded and dropped

    Raises
    ------
    InputError
      Nothing with area is left (empty mesh, all NaN, all degenerate).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise InputError(source, "empty mesh (no vertices or no faces)")
    f = f.astype(np.int64)
    in_range = ((f >= 0) & (f < len(v))).all(axis=1)
    finite = np.isfinite(v).all(axis=1)
    keep = in_range.copy()
    keep[in_range] = finite[f[in_range]].all(axis=1)
    notes = {"input_vertices": len(v), "input_faces": len(f), "dropped_non_finite_or_bad_faces": int((~keep).sum())}
    f = f[keep]
    if len(f) == 0:
        raise InputError(source, "no face with finite vertices")
    # weld: vertices equal up to 1e-9 of the extent become one
    used = np.unique(f)
    extent = float(np.ptp(v[used], axis=0).max())
    if extent <= 0:
        raise InputError(source, "zero-size mesh (all vertices coincide)")
    key = np.round(v[used] / (extent * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    remap = np.empty(len(v), dtype=np.int64)
    remap[used] = inverse.ravel()
    f = remap[f]
    v = v[used][first]
    notes["welded_vertices"] = int(len(used) - len(v))
    # drop faces that collapse (repeated index or no area)
    area = topology.face_areas(v, f)
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]) & (area > (extent * 1e-12) ** 2)
    notes["dropped_degenerate_faces"] = int((~good).sum())
    f = f[good]
    if len(f) == 0:
        raise InputError(source, "every face is degenerate (no surface area)")
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], notes


class _Level:
    """What every registration reuses about one template resolution."""

    def __init__(self, segments):
        from acapkit.geometry.template import box_mesh

        if segments == 30:
            t = get_template()
            vertices, faces, ref = t.vertices, t.faces, t.acap
        else:
            vertices, faces = box_mesh(segments)
            ref = acap.ACAPReference(vertices, faces)
        n = len(vertices)
        self.vertices, self.faces, self.acap = vertices, faces, ref
        # uniform edge weights: the template's cotangent weights vanish on quad diagonals,
        # which would leave shear unregularised
        self.laplacian = topology.laplacian(ref.edges, np.ones(len(ref.edges)), n).tocsr()
        e = vertices[ref.src] - vertices[ref.dst]
        self.arap_operator = acap.one_ring_operator(ref.src, ref.dst, e, n)
        self.neighbors = topology.adjacency(ref.edges, n)
        self.face_normals = _face_normals(vertices, faces)
        self.degree = np.asarray(self.neighbors.sum(axis=1)).ravel()
        # faces around each vertex, padded with -1 (closest-point queries)
        vf = topology.vertex_face_incidence(faces, n).tocsr()
        width = int(np.diff(vf.indptr).max())
        self.vertex_faces = -np.ones((n, width), dtype=np.int64)
        for k in range(width):
            has = np.diff(vf.indptr) > k
            self.vertex_faces[has, k] = vf.indices[vf.indptr[:-1][has] + k]
        # the fold test's pieces (:func:`_folded_faces`, called every untangle and
        # fold-free step): face corners and edge ends as contiguous index arrays, and the
        # sum of a face's corner gradients as one sparse product
        self.corners = [np.ascontiguousarray(faces[:, k]) for k in range(3)]
        self.edge_ends = [np.ascontiguousarray(ref.edges[:, k]) for k in range(2)]
        m = len(faces)
        self.corner_sum = sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), faces.ravel())), shape=(m, n))
        self.length_scale = acap.NORMAL_ROW_SCALE / ref.degree
        self.moment_inv_entries = np.ascontiguousarray(ref.moment_inv.reshape(n, 9).T)  # (9, n)
        self.fold_pieces = _FoldPieces(self)

    def arap_rhs(self, rotations_times_box):
        """``b_i = sum_j (R_i + R_j) B e_ij`` for ``(n, 3, 3)`` matrices ``R_i B``, ``(n, 3)``."""
        return (self.arap_operator @ rotations_times_box.reshape(-1)).reshape(-1, 3)

    def upsample_from(self, coarse):
        """Sparse ``(n, n_coarse)`` map: barycentric interpolation of a coarser level's
        vertices at this level's vertices (both tile the same cube)."""
        tri = coarse.vertices[coarse.faces]
        _, cand = cKDTree(tri.mean(axis=1)).query(self.vertices, k=8)
        best = np.zeros(len(self.vertices), dtype=np.int64)
        best_d = np.full(len(self.vertices), np.inf)
        for k in range(cand.shape[1]):
            c = closest_points_on_triangles(self.vertices, tri[cand[:, k]])
            d = np.linalg.norm(c - self.vertices, axis=1)
            better = d < best_d - 1e-12
            best[better], best_d[better] = cand[better, k], d[better]
        bary = _barycentric(self.vertices, tri[best])
        rows = np.repeat(np.arange(len(self.vertices)), 3)
        shape = (len(self.vertices), len(coarse.vertices))
        return sp.csr_matrix((bary.ravel(), (rows, coarse.faces[best].ravel())), shape=shape)


@functools.lru_cache(maxsize=4)
def _level(segments):
    return _Level(segments)


@functools.lru_cache(maxsize=4)
def _upsampling(fine, coarse):
    return _level(fine).upsample_from(_level(coarse))


def register(vertices, faces, options=Options(), source="part"):
    """Deform the template onto a part mesh.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
      The part: any triangle soup (several components, duplicated vertices, not
      watertight are all fine); it is cleaned first (:func:`clean_mesh`).
    options : Options
    source : str   names the part in errors

    Returns
    -------
    Registration

    Raises
    ------
    InputError
      Nothing usable in the mesh.
    """
    if not options.levels or options.levels[-1][0] != 30:
        raise ValueError("the last registration level must be the template (30 segments)")
    if options.local_model not in ("affine", "rigid"):
        raise ValueError(f"unknown local_model {options.local_model!r} (affine or rigid)")
    start = time.perf_counter()
    v, f, notes = clean_mesh(vertices, faces, source)
    box = obb.fit_obb(v, min_relative_size=max(options.min_thickness, obb.MIN_RELATIVE_SIZE), source=source)
    # normalised frame: centred on the box, unit bounding-box diagonal
    centre = box.center
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    target_v = (v - centre) / scale
    samples, sample_faces = sample_surface(target_v, f, options.samples, options.seed, return_faces=True)
    face_normals = outward_normals(target_v, f, (box.rotation, box.size / scale))
    normals = face_normals[sample_faces]
    samples, normals, flat = _two_sided_if_flat(samples, normals, target_v, f, box, scale, seed=options.seed)
    reverse = samples[:: max(1, len(samples) // options.reverse_samples)]

    # the template placed in the box (the regulariser's rest shape): x = B p, B = R diag(size) * 2
    B = box.rotation * (box.size * 2.0) / scale
    spacing = np.sqrt(topology.face_areas(target_v, f).sum() / len(samples))  # between samples
    target = _Target(samples, normals, spacing)
    # a sheet has no centre curve to bend along: it starts from the box, or from the box
    # mapped onto its outline (below)
    distance = _SampleDistance(samples)
    ratio = 0.0 if flat else options.bent_start
    place, start_name = _start(
        samples, box.rotation, box.size / scale, B, distance, ratio, lambda: _has_reflex_edge(target_v, f, face_normals)
    )
    if start_name in ("bent", "profile"):
        options = replace(options, reverse_weight=0.0)
    radial = _radial_placement(target_v, f, box.rotation, box.size / scale, B) if flat else None
    fine = _level(options.levels[-1][0])  # the template's own level: the result is on its vertices

    def fold_free_fit(first):
        iterations, rigid0, rigid1 = options.fold_free_restart
        rigidity = (rigid0, rigid1)
        edges = None  # a sheet's edges are its outline, which its rim samples already cover
        if options.sharp_edges and not flat:
            edges = _sharp_edge_points(target_v, f, face_normals, options.sharp_edges[0], spacing)
        y = _fit_level(
            fine, first(fine.vertices), B, target, reverse, iterations, rigidity, options, fold_free=True, edges=edges
        )
        z, steps = _untangle(y, fine, target.project)
        if _folded_faces(fine, z).sum() > _folded_faces(fine, y).sum():
            return y, 0  # the untangle made it worse (it can: 2 folded faces became 807 on a disc)
        return z, steps

    refit = restart = None
    t = fine.vertices
    radial_first = radial is not None and distance(radial(t)) < options.bent_start * distance(place(t))
    if options.fold_free_restart and radial_first:
        # a sheet whose outline is not its box (a disc): the fit from the box folds where
        # the box's corners must retract onto the outline (115 faces); from the radial start
        # with fold-free steps it does not, and the coarse levels would only cost time
        x, untangle_steps = fold_free_fit(radial)
        start_name = "radial"
    elif options.fold_free_restart and start_name == "profile":
        # a branching part (a T) or one with a sharp concave edge (an L): the profile start
        # is fold-free and already has the reflex corners; the coarse-to-fine fit from it
        # folded 88 faces on the T, which the restart then had to undo from this same
        # start, so it takes the fold-free fit alone
        x, untangle_steps = fold_free_fit(place)
    else:
        x, level_start = _fit_levels(place, B, target, reverse, options)
        x, untangle_steps = _untangle(x, fine, target.project)
        # the refit never folds more than its start, the untangled coarse fit; where that is
        # folded too (the L parts, the torus segment) it cannot be relied on to end fold-free
        # and the restart below, from the fold-free start placement, is what helps
        if options.fold_free_refit and _folded_faces(fine, x).any() and not _folded_faces(fine, level_start).any():
            _, iterations, rigid0, rigid1 = options.levels[-1]
            y = _fit_level(fine, level_start, B, target, reverse, iterations, (rigid0, rigid1), options, fold_free=True)
            y, steps = _untangle(y, fine, target.project)
            refit = bool(_folded_faces(fine, y).sum() < _folded_faces(fine, x).sum())
            if refit:
                x, untangle_steps = y, steps
        if options.fold_free_restart and _folded_faces(fine, x).any():
            y, steps = fold_free_fit(place)
            fewer = _folded_faces(fine, y).sum() < _folded_faces(fine, x).sum()
            restart = bool(fewer and distance(y) <= 2.0 * distance(x))
            if restart:
                x, untangle_steps = y, steps
    registered = x * scale + centre
    seconds = time.perf_counter() - start
    report = quality_report(registered, v, f, options.report_samples, options.seed, box=box)
    report.update(
        cleaning=notes,
        start=start_name,
        flat=flat,
        untangle_steps=untangle_steps,
        fold_free_refit=refit,
        fold_free_restart=restart,
        seconds=round(seconds, 4),
        report_seconds=round(time.perf_counter() - start - seconds, 4),
    )
    return Registration(registered, box, report)


def _fit_levels(place, B, target, reverse, options):
    """The coarse-to-fine fit from a placement: the template's vertices and the last
    level's start (the interpolated, untangled coarser fit)."""
    x, previous = None, None
    for segments, iterations, rigid0, rigid1 in options.levels:
        level = _level(segments)
        if x is None:
            x = place(level.vertices)
        else:  # interpolating a coarse fit folds a few fine faces where it bends sharply
            x, _ = _untangle(_upsampling(segments, previous) @ x, level, target.project)
        level_start = x
        x = _fit_level(level, x, B, target, reverse, iterations, (rigid0, rigid1), options)
        previous = segments
    return x, level_start


def _two_sided_if_flat(samples, normals, target_v, target_f, box, scale, rim_samples=2000, seed=0):
    """For a flat part (thinner than the registration box's minimum thickness), the target
    as the box sees it: a slab of the box's thickness around the part's outline.

    A zero-thickness sheet has one surface and one normal per face, and no rim; the
    template is a closed box, so without this its far side has nothing facing it to fit
    and its near side is pulled through the sheet onto the far side (every triangle
    inverted). The samples are put on the part's mid-plane, every other one moved half
    the box's thickness to each side, facing out; ``rim_samples`` of them go to the
    outline (edges whose faces all lie on one side in the plane), spread across the
    thickness, facing out in the plane, so the box's sides have a rim to fit.

    Returns
    -------
    samples, normals : (s, 3) float   unchanged where the part is not flat
    flat : bool
    """
    k = int(np.argmin(box.size))
    axis = box.rotation[:, k]
    height = target_v @ axis
    half = 0.5 * box.size[k] / scale
    if np.ptp(height) >= (1.0 - 1e-6) * 2.0 * half:  # the box is the part's own: not flat
        return samples, normals, False
    mid = float(np.median(height))
    plane = samples - np.outer(samples @ axis - mid, axis)
    rim, rim_normals = _outline_samples(target_v, target_f, axis, rim_samples, seed)
    n = len(samples) - len(rim)
    top, bottom = plane[0:n:2], plane[1:n:2]
    rng = np.random.default_rng(seed)
    across = rng.uniform(-half, half, len(rim))
    rim = rim - np.outer(rim @ axis - mid, axis) + across[:, None] * axis
    out = np.vstack([top + half * axis, bottom - half * axis, rim])
    facing = np.vstack([np.broadcast_to(axis, top.shape), np.broadcast_to(-axis, bottom.shape), rim_normals])
    return out, facing, True


def _outline_edges(vertices, faces, axis):
    """The outline of a flat mesh seen along ``axis``: edges whose faces all lie on one
    side of them, once each, as end points ``a, b`` ``(e, 3)`` and ``side`` ``(e,)``, the
    sign of ``((b - a) x (faces' side)) . axis``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(e, axis=1)  # sides relative to each edge's one direction
    a, b = vertices[key[:, 0]], vertices[key[:, 1]]
    side = np.sign(np.cross(b - a, vertices[opposite] - a) @ axis)
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.ravel()
    lo = np.full(group.max() + 1, np.inf)
    hi = np.full(group.max() + 1, -np.inf)
    np.minimum.at(lo, group, side)
    np.maximum.at(hi, group, side)
    outline = np.flatnonzero(lo[group] == hi[group])
    outline = outline[np.unique(group[outline], return_index=True)[1]]  # one half-edge per edge
    return a[outline], b[outline], side[outline]


def _outline_samples(vertices, faces, axis, count, seed):
    """Points ``(c, 3)`` on the outline of a flat mesh seen along ``axis``
    (:func:`_outline_edges`), by length, and their outward in-plane normals."""
    a, b, s = _outline_edges(vertices, faces, axis)
    if len(a) == 0 or count <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    length = np.linalg.norm(b - a, axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(a), size=count, p=length / length.sum())
    t = rng.uniform(0.0, 1.0, count)[:, None]
    out = np.cross(b - a, axis) * s[:, None]  # in the plane, away from the faces
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    return a[pick] + t * (b[pick] - a[pick]), out[pick]


def _radial_placement(vertices, faces, rotation, size, B, corner_push=0.005):
    """The box mapped onto a flat part's outline, as a placement function, or None where
    the outline is not star-shaped from the box's centre (holes are spanned: :func:`_outer_loop`).

    In the plane, the box's rectangle is mapped onto the ellipse inscribed in it by the
    square-to-disc "elliptical grid" map ``(u sqrt(1 - v^2 / 2), v sqrt(1 - u^2 / 2))``
    (smooth inside: a plain radial map has a kink along the box's diagonals, where it
    folded 9-12 faces of the thin template), then along the rays from the box's centre
    onto the outline; across the plane nothing moves. Where the outline is star-shaped
    (every ray meets it once) the scale per ray is positive and continuous, no face
    turns over, and the box's sides land on the outline. The four corner columns go
    ``corner_push`` beyond it: a corner triangle of a cap has its three vertices on the
    rim, and on one straight edge of the outline it would have no area.

    Parameters
    ----------
    vertices : (n, 3) float   the part, in the box-centred normalised frame
    faces : (m, 3) int
    rotation, size : the box's axes (columns) and edge lengths in that frame
    B : (3, 3) float          the template-to-box placement
    """
    k = int(np.argmin(size))
    plane = [i for i in range(3) if i != k]
    a, b, _ = _outline_edges(vertices, faces, rotation[:, k])
    if len(a) < 3:
        return None
    a, b = _outer_loop((a @ rotation)[:, plane], (b @ rotation)[:, plane])
    half = 0.5 * size[plane]
    origin = np.zeros(2)

    def onto_outline(p):
        """In-plane positions on the inscribed ellipse, whether each one's ray meets the
        outline once, and the scale factor onto it."""
        u = np.clip(p[:, plane] / HALF_EXTENT, -1.0, 1.0)
        e = u * np.sqrt(1.0 - 0.5 * u[:, ::-1] ** 2) * half
        r = np.linalg.norm(e, axis=1)
        d = e / np.maximum(r, 1e-300)[:, None]
        t_outline, t_far = _ray_hits_2d(origin, d, a, b)
        inside = r > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            once = np.isfinite(t_outline) & (t_far - t_outline <= 1e-9 * t_outline)
            factor = np.where(inside, t_outline * np.sqrt(((d / half) ** 2).sum(axis=1)), 1.0)
        corner = (np.abs(u) >= 1.0 - 1e-9).all(axis=1)
        return e, inside & ~once, np.where(corner, 1.0 + corner_push, 1.0) * factor

    if onto_outline(get_template().vertices)[1].any():
        return None

    def place(p):
        e, _, factor = onto_outline(p)
        x = p @ B.T @ rotation
        x[:, plane] = e * factor[:, None]
        return x @ rotation.T

    return place


def _outer_loop(a, b):
    """The outline's segments ``a -> b`` ``(e, 2)`` that bound the part from outside.

    The outline of a flat part with holes (a ring) is several closed loops; the box is
    mapped onto the outer one and spans the holes (the template is a closed surface:
    every fold-free fit of it does). Loops are the connected pieces of the segments;
    the outer one is the widest, and the others are holes if their bounding boxes lie in
    its own. Otherwise (separate pieces side by side) all segments are returned, and no
    ray from the centre meets them once.
    """
    ends, ids = np.unique(np.round(np.vstack([a, b]), 12), axis=0, return_inverse=True)
    ids = ids.ravel()
    n = len(a)
    graph = sp.coo_matrix((np.ones(n), (ids[:n], ids[n:])), shape=(len(ends), len(ends)))
    count, piece = connected_components(graph, directed=False)
    if count == 1:
        return a, b
    loop = piece[ids[:n]]
    lo = np.array([a[loop == i].min(axis=0) for i in range(count)])
    hi = np.array([a[loop == i].max(axis=0) for i in range(count)])
    outer = int(np.argmax((hi - lo).prod(axis=1)))
    if not ((lo >= lo[outer]).all() and (hi <= hi[outer]).all()):
        return a, b
    return a[loop == outer], b[loop == outer]


def _ray_hits_2d(origin, directions, a, b, chunk_entries=2**21):
    """Where the rays ``origin + t d`` (``d`` unit ``(k, 2)``, ``t > 0``) cross the
    segments ``a -> b`` ``(m, 2)``, ends included.

    Returns
    -------
    near, far : (k,) float   the nearest and farthest crossing (inf, -inf: none); equal
                             where a ray crosses once (at a shared end: twice, at one t)
    """
    e, w = b - a, a - origin
    near, far = np.full(len(directions), np.inf), np.full(len(directions), -np.inf)
    chunk = max(1, chunk_entries // max(len(a), 1))  # rays per pass: (rays, segments) arrays of 16 MiB
    for lo in range(0, len(directions), chunk):
        d = directions[lo : lo + chunk, None, :]
        den = d[..., 0] * e[:, 1] - d[..., 1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
            s = (w[:, 0] * d[..., 1] - w[:, 1] * d[..., 0]) / den
        hit = (t > 0) & (s >= -1e-12) & (s <= 1.0 + 1e-12)
        near[lo : lo + chunk] = np.where(hit, t, np.inf).min(axis=1)
        far[lo : lo + chunk] = np.where(hit, t, -np.inf).max(axis=1)
    return near, far


def _manifold_edges(faces):
    """The edges of exactly two faces: the ``(3m, 2)`` half-edges (face ``k``'s are rows
    ``k``, ``m + k``, ``2m + k``), each half-edge's face, and for each such edge its two
    half-edges (``first``, ``second``: indices into them)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    _, group, count = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    order = np.argsort(group, kind="stable")
    order = order[count[group[order]] == 2]  # each manifold edge's two half-edges, adjacent
    return half, owner, order[0::2], order[1::2]


def _sharp_edge_points(vertices, faces, face_normals, angle, spacing):
    """Points ``(k, 3)`` every ``spacing`` along the part's sharp edges: edges of exactly
    two faces whose outward normals turn by more than ``angle`` degrees (convex or
    concave); none where the mesh has no such edge."""
    half, owner, first, second = _manifold_edges(faces)
    e = np.sort(half, axis=1)
    cos = np.einsum("ij,ij->i", face_normals[owner[first]], face_normals[owner[second]])
    sharp = first[cos < np.cos(np.radians(angle))]
    a, b = vertices[e[sharp, 0]], vertices[e[sharp, 1]]
    k = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing)).astype(np.int64)
    edge = np.repeat(np.arange(len(k)), k)
    t = (np.arange(len(edge)) - np.repeat(np.cumsum(k) - k, k) + 0.5) / k[edge]
    return a[edge] + t[:, None] * (b[edge] - a[edge])


#: A part has a reflex edge where two faces turn inwards by more than this (degrees).
REFLEX_EDGE = 45.0


def _has_reflex_edge(vertices, faces, face_normals, angle=REFLEX_EDGE):
    """Whether the part has a sharp concave edge (the L's inner corner): an edge of two
    faces whose outward normals turn by more than ``angle`` degrees, with the second
    face's far corner on the outer side of the first face's plane. Only edges whose two
    faces, turned outward, run along it in opposite directions count: in a face soup
    wound one way and another, a face the outward vote got wrong would make its
    neighbours' edges read as folded back (the leg soup: twelve edges, turning 135-180
    degrees)."""
    faces = np.asarray(faces)
    half, owner, first, second = _manifold_edges(faces)
    if len(first) == 0:
        return False
    flip = np.einsum("ij,ij->i", _face_normals(vertices, faces), face_normals) < 0
    a = np.where(flip[owner[first], None], half[first, ::-1], half[first])
    b = np.where(flip[owner[second], None], half[second, ::-1], half[second])
    consistent = (a[:, 0] == b[:, 1]) & (a[:, 1] == b[:, 0])
    n1, n2 = face_normals[owner[first]], face_normals[owner[second]]
    turned = np.einsum("ij,ij->i", n1, n2) < np.cos(np.radians(angle))
    other = faces[owner[second]]
    far = other[np.arange(len(other)), np.argmax((other != half[second, :1]) & (other != half[second, 1:]), axis=1)]
    inwards = np.einsum("ij,ij->i", vertices[far] - vertices[half[first, 0]], n1) > 0
    return bool((consistent & turned & inwards).any())


class _Target:
    """The part as the registration sees it: oriented surface samples and a KD-tree."""

    def __init__(self, samples, normals, spacing):
        self.samples, self.normals, self.spacing = samples, normals, spacing
        self.tree = cKDTree(samples)

    def nearest(self, points):
        """Nearest samples' positions and normals, ``(k, 3)`` each."""
        _, i = self.tree.query(points)
        return self.samples[i], self.normals[i]

    def project(self, points):
        """Feet of points on the tangent planes of their nearest samples, ``(k, 3)``."""
        s, nrm = self.nearest(points)
        return points - np.einsum("ij,ij->i", points - s, nrm)[:, None] * nrm


def _fit_level(level, x, B, target, reverse, iterations, rigidity, options, fold_free=False, edges=None):
    """Gauss-Newton iterations of the non-rigid ICP on one template resolution
    (``fold_free``: each step through :func:`_fold_free_step`; ``edges``: points on the
    part's sharp edges, which pull their nearest template vertex where the template's
    surface is more than two sample spacings away, with ``options.sharp_edges[1]``)."""
    n = len(x)
    faces = level.faces
    rest = level.vertices @ B.T
    rest_normals = topology.vertex_normals(rest, faces)
    rest_edges = rest[level.acap.src] - rest[level.acap.dst]
    normal_weight = float(np.einsum("ij,ij->i", rest_edges, rest_edges).mean())
    moment_inv = _rest_moment_inverse(level, B, normal_weight * rest_normals[:, :, None] * rest_normals[:, None, :])
    w_reverse = options.reverse_weight * n / len(reverse)
    rigid0, rigid1 = rigidity
    folded = None  # the fold-free steps' folded faces at x, carried from step to step
    for k in range(iterations):
        progress = k / max(iterations - 1, 1)
        lam = rigid0 * (rigid1 / rigid0) ** progress
        normals_x = topology.vertex_normals(x, faces)
        # forward: template vertex -> tangent plane of its nearest sample, where the
        # surfaces face the same way (so the two sides of a thin panel stay apart)
        s, nrm = target.nearest(x)
        foot = x - np.einsum("ij,ij->i", x - s, nrm)[:, None] * nrm
        weight = np.where(np.einsum("ij,ij->i", normals_x, nrm) > options.min_facing, 1.0, 0.0)
        data = sp.diags(weight)
        rhs = weight[:, None] * foot
        # reverse: target samples far from the template pull the closest point of the
        # template's surface (barycentric, so the pull spreads over a triangle); it
        # fades out, having done its job of covering what the box start missed
        rev_w = w_reverse * (1.0 - progress)
        if rev_w > 0:
            W, far = _closest_on_template(level, x, reverse, 2.0 * target.spacing)
            if len(far):
                data = data + rev_w * (W.T @ W)
                rhs += rev_w * (W.T @ reverse[far])
        if edges is not None and len(edges):
            # sharp edges the template cuts across (the L's outer corner: one template edge
            # chamfers it) pull their nearest vertex into the edge; point-to-plane has no
            # force along the part's faces, so nothing else moves a vertex there
            gap, hit = cKDTree(x).query(edges)  # gated by the nearest vertex's distance
            far = gap > 2.0 * target.spacing
            hit = hit[far]
            if len(hit):
                count = np.bincount(hit, minlength=n).astype(np.float64)
                pulled = count > 0
                mean = np.stack([np.bincount(hit, edges[far, i], n) for i in range(3)], axis=1)[pulled]
                w_edge = options.sharp_edges[1]
                data = data + sp.diags(np.where(pulled, w_edge, 0.0))
                rhs[pulled] += w_edge * mean / count[pulled, None]
        # local maps from the one-ring covariances between the current shape and the
        # placed template, with the vertex normals as one more pair so flat one-rings
        # have full rank (the identity for x = rest)
        cov = (level.acap.encode_operator @ x.reshape(-1)).reshape(n, 3, 3) @ B.T
        cov += normal_weight * normals_x[:, :, None] * rest_normals[:, None, :]
        if options.local_model == "affine":
            M = cov @ moment_inv  # least-squares gradient: a shrinking region stays flat
        else:
            M, _ = acap.polar(cov)  # ARAP: edge lengths kept, so compression buckles
        rhs += lam * level.arap_rhs(M @ B)
        A = ((2.0 * lam) * level.laplacian + data).tocsr()
        step = _block_cg(A, rhs, x)
        if fold_free:
            x, folded = _fold_free_step(level, x, step, folded, return_folded=True)
        else:
            x = step
    return x


#: Fractions of a fold-free step tried where holding vertices does not stop it folding.
STUCK_STEPS = (0.5, 0.25, 0.125)


def _fold_free_step(level, x, proposal, folded=None, rings=2, max_tries=6, return_folded=False):
    """Move ``x`` to ``proposal`` except where that would fold a face that ``x`` does not.

    Vertices of the faces the step would fold (inverted, or with a corner whose
    deformation gradient has ``det <= 0``) and ``rings`` rings around them keep their
    positions this iteration, the held region growing until nothing new folds; the next
    iteration tries them again. Faces already folded at ``x`` do not count, and ``x``
    itself is the last candidate, so the result never folds more than ``x``. (Halving
    the held vertices' steps instead of holding them was less accurate on the CAD slabs:
    Chamfer 1.1e-4 against 8e-5 of the diagonal.) Where holding does not help within
    ``max_tries``, the whole step shortened (:data:`STUCK_STEPS`) is tried before ``x``:
    the disc's fit from its radial start had 8 of its 30 steps stuck (nothing moved).

    Parameters
    ----------
    folded : (m,) bool, optional   :func:`_folded_faces` at ``x`` if known (the previous
                                   step's ``return_folded``), saving one test per step

    Returns
    -------
    (n, 3) float   the accepted positions
    (m,) bool      their folded faces, with ``return_folded``
    """
    before = _folded_faces(level, x) if folded is None else folded
    held = np.zeros(len(x), dtype=bool)
    y, at_y = proposal, _folded_faces(level, proposal)
    for attempt in range(max_tries + 1):
        if held.all():
            break  # every vertex held: nothing would move
        new = at_y & ~before
        if not new.any():
            return (y, at_y) if return_folded else y
        if attempt == max_tries:
            break
        was = held.copy()
        held[level.faces[new].ravel()] = True
        for _ in range(rings):
            held |= (level.neighbors @ held.astype(np.float64)) > 0
        y = np.where(held[:, None], x, proposal)
        at_y = _folded_faces(level, y, _faces_near(level, held & ~was), at_y)  # only where y changed
    for t in STUCK_STEPS:  # the whole step shortened (from a fold-free x, a short enough one is)
        y = x + t * (proposal - x)
        at_y = _folded_faces(level, y)
        if not (at_y & ~before).any():
            return (y, at_y) if return_folded else y
    return (x, before) if return_folded else x


def _folded_faces(level, x, faces=None, out=None):
    """``(m,) bool``: faces of a level inverted (:func:`count_inverted`'s test) or with a
    corner whose one-ring deformation gradient has ``det <= 0`` (a reflected ACAP feature).

    The same test as ``acap.ACAPReference.deformation_gradients`` followed by
    :func:`_inverted_faces`, fused: the deformed face normals are computed once (for the
    normal rows and the orientation test), the corners' gradients summed by one sparse
    product (the sign test needs no mean) and the determinants and cofactors written out,
    about 2x faster than the general functions; this test is most of an untangle step's
    and a fold-free step's cost.

    Parameters
    ----------
    faces : (k,) int, optional   test only these faces (sorted, unique) and write their
                                 flags into ``out`` ``(m,) bool``, which is returned. A
                                 face's flag depends on its corners and their one-rings
                                 only, so after a few vertices moved (:func:`_faces_near`)
                                 this gives the whole test's flags, bit for bit (the same
                                 sums in the same order), at a fraction of its cost
    """
    if faces is None:
        return _fold_test(level, x, level.fold_pieces)
    if len(faces):
        out[faces] = _fold_test(level, x, _FoldPieces(level, faces))
    return out


class _FoldPieces:
    """What :func:`_fold_test` needs of some faces: their corners, the rows of the sparse
    maps at those corners, and the faces and edges those rows read (None: all)."""

    def __init__(self, level, faces=None):
        ref = level.acap
        self.faces, self.corner_ends = faces, level.corners
        self.corners = self.around_faces = self.around_edges = None
        self.face_incidence, self.edge_incidence = ref.face_incidence, ref.edge_incidence
        self.encode, self.corner_sum = ref.encode_operator, level.corner_sum
        self.normal_rows, self.moment_inv = ref.normal_rows, level.moment_inv_entries
        self.length_scale = level.length_scale
        if faces is None:
            return
        self.corner_ends = [k[faces] for k in level.corners]
        c = self.corners = _members(self.corner_ends, len(level.vertices))
        self.face_incidence, self.edge_incidence = ref.face_incidence[c], ref.edge_incidence[c]
        self.encode = ref.encode_operator[(9 * c[:, None] + np.arange(9)).ravel()]
        self.corner_sum = level.corner_sum[faces]
        self.normal_rows, self.moment_inv = ref.normal_rows[c], level.moment_inv_entries[:, c]
        self.length_scale = level.length_scale[c]
        self.around_faces = _members([self.face_incidence.indices], len(level.faces))
        self.around_edges = _members([self.edge_incidence.indices], len(level.edge_ends[0]))


def _members(indices, size):
    """The sorted distinct values ``(k,)`` of some index arrays below ``size``."""
    mask = np.zeros(size, dtype=bool)
    for i in indices:
        mask[i] = True
    return np.flatnonzero(mask)


def _scatter(values, index, size):
    """``values`` at rows ``index`` of zeros of ``size`` rows (``values`` where index is None)."""
    if index is None:
        return values
    out = np.zeros((size,) + values.shape[1:], dtype=values.dtype)
    out[index] = values
    return out


def _unit_rows(rows):
    """Rows ``(k, 3)`` over their lengths (zero rows stay zero)."""
    return rows / np.maximum(np.sqrt(np.einsum("ij,ij->i", rows, rows)), 1e-300)[:, None]


def _fold_test(level, x, pieces):
    """:func:`_folded_faces` of ``pieces.faces`` (all where None), ``(k,) bool``."""
    n, m = len(x), len(level.faces)
    c0, c1, c2 = pieces.corner_ends
    p0 = x[c0]
    fn = topology.cross(x[c1] - p0, x[c2] - p0)  # deformed face normals, unnormalised
    if pieces.faces is None:
        unit = _unit_rows(fn)
    else:  # the unit normals of the faces around the corners (their normal rows)
        f = level.faces[pieces.around_faces]
        around = topology.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
        unit = _scatter(_unit_rows(around), pieces.around_faces, m)
    normals = _unit_rows(pieces.face_incidence @ unit)  # unit face normals summed, as the ACAP reference
    ends = level.edge_ends
    if pieces.around_edges is not None:
        ends = [k[pieces.around_edges] for k in ends]
    e = x[ends[0]] - x[ends[1]]
    lengths = _scatter(np.sqrt(np.einsum("ij,ij->i", e, e)), pieces.around_edges, len(level.edge_ends[0]))
    normals *= ((pieces.edge_incidence @ lengths) * pieces.length_scale)[:, None]
    k = len(normals)
    cross = (pieces.encode @ x.reshape(-1)).reshape(k, 3, 3)
    cross += normals[:, :, None] * pieces.normal_rows[:, None, :]
    C, M = cross.reshape(k, 9).T, pieces.moment_inv
    T = np.empty((9, k))  # the gradients' entries, row-major, written out (2x a stacked matmul)
    for i in range(3):
        for j in range(3):
            T[3 * i + j] = C[3 * i] * M[j] + C[3 * i + 1] * M[3 + j] + C[3 * i + 2] * M[6 + j]
    reflected = _scatter(acap._det(T) <= 0, pieces.corners, n)
    cof = acap._cofactors((pieces.corner_sum @ _scatter(T.T, pieces.corners, n)).T)  # cofactors of the corner sums
    r = level.face_normals if pieces.faces is None else level.face_normals[pieces.faces]
    predicted = [cof[3 * i] * r[:, 0] + cof[3 * i + 1] * r[:, 1] + cof[3 * i + 2] * r[:, 2] for i in range(3)]
    folded = predicted[0] * fn[:, 0] + predicted[1] * fn[:, 1] + predicted[2] * fn[:, 2] <= 0
    return folded | reflected[c0] | reflected[c1] | reflected[c2]


def _faces_near(level, moved):
    """Sorted faces ``(k,)`` whose fold test (:func:`_folded_faces`) can change when the
    vertices ``moved`` ``(n,) bool`` move: those with a corner in or next to them."""
    near = moved | ((level.neighbors @ moved.astype(np.float64)) > 0)
    return np.flatnonzero((level.corner_sum @ near.astype(np.float64)) > 0)


def _rest_moment_inverse(level, B, normal_pairs):
    """Inverse one-ring second moments of the placed template, ``(n, 3, 3)``.

    ``(sum_j w_ij (B e_ij)(B e_ij)^T + normal_pairs_i)^-1``, with the same edge weights as
    the covariances, so ``cov @ inverse`` is the one-ring's least-squares gradient
    relative to the placed template.

    Parameters
    ----------
    B : (3, 3) float              the template's placement
    normal_pairs : (n, 3, 3)      the normal pair's term, ``w n_rest n_rest^T``
    """
    ref = level.acap
    edge_moment = np.linalg.inv(ref.moment_inv) - ref.normal_rows[:, :, None] * ref.normal_rows[:, None, :]
    return np.linalg.inv(B @ edge_moment @ B.T + normal_pairs)


def _block_cg(A, B, X, tol=1e-6, max_iter=200):
    """Jacobi-preconditioned conjugate gradients on the columns of ``B`` at once.

    ``A`` is symmetric positive definite (a Laplacian plus a positive diagonal) and
    ``X`` the previous iterate, so a few dozen products suffice: far cheaper than a
    new factorisation each iteration. A relative residual of 1e-6 is ample for a
    Gauss-Newton step (1e-8 took ~10% longer for the same Chamfer to 3 digits; 1e-5 left
    a vertex of the bevelled bar with a zero gradient determinant).
    """
    inv_diag = 1.0 / A.diagonal()
    R = B - A @ X
    Z = inv_diag[:, None] * R
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    limit = tol * np.linalg.norm(B, axis=0).max()
    for _ in range(max_iter):
        if np.linalg.norm(R, axis=0).max() <= limit:
            break
        AP = A @ P
        alpha = rz / np.maximum(np.einsum("ij,ij->j", P, AP), 1e-300)
        X = X + alpha * P
        R = R - alpha * AP
        Z = inv_diag[:, None] * R
        rz_new = np.einsum("ij,ij->j", R, Z)
        P = Z + (rz_new / np.maximum(rz, 1e-300)) * P
        rz = rz_new
    return X


def quality_report(registered, target_vertices, target_faces, samples=10000, seed=0, box=None):
    """How well a registered template fits a part.

    Parameters
    ----------
    registered : (5402, 3) float    the deformed template
    target_vertices : (n, 3) float
    target_faces : (m, 3) int
    samples : int                   surface samples on each side (>= 10k for the report)
    box : Box, optional             the OBB the template started from (for ``min_det``)

    Returns
    -------
    dict
      ``chamfer_mean`` / ``chamfer_mean_sq``: the symmetric Chamfer distance (mean of the
      two directions' mean distance / mean squared distance, exact point-to-surface),
      ``hausdorff``: the larger of the two directions' maxima, all over the part's
      bounding-box diagonal (squared: over the diagonal squared); ``inverted_triangles``:
      faces whose normal points against the normal the local deformation predicts
      (``cof(T) n`` with ``T`` the mean vertex deformation gradient); ``min_det``: the
      smallest per-vertex deformation-gradient determinant relative to the template
      placed in ``box`` (1 = volume kept, <= 0 = inverted); ``folded``: any inverted
      triangle or ``min_det <= 0`` (a vertex whose ACAP feature is a reflection);
      ``acap_roundtrip_mean`` / ``acap_roundtrip_max``: vertex distances between the
      registered template and the decode of its ACAP features as the preprocess writes
      them (:func:`acap_round_trip`), ``acap_fits_roundtrip_max`` the same with the
      authors' fits alone (about an edge length at a sharp crease); ``diagonal``;
      ``inside_samples``: the part's samples left out as inside its material.

      Where the part is several pieces (a union given as a soup: a T of two boxes), its
      surface is the union's boundary: its samples whose outward side lies inside the
      material (:func:`_inside_material`: the stem's top face inside the bar) are left
      out of the part's side. A part of one piece keeps every sample. The template's side
      measures against all the part's faces.
    """
    t = get_template()
    diag = float(np.linalg.norm(np.ptp(target_vertices, axis=0)))
    a = sample_surface(registered, t.faces, samples, seed)
    b, b_faces = sample_surface(target_vertices, target_faces, samples, seed + 1, return_faces=True)
    target_faces = np.asarray(target_faces)
    inside = np.zeros(len(b), dtype=bool)
    if _pieces(target_faces, len(target_vertices)) > 1:
        box = obb.fit_obb(target_vertices) if box is None else box
        face_normals = outward_normals(target_vertices - box.center, target_faces, (box.rotation, box.size))
        inside = _inside_material(b, face_normals[b_faces], target_vertices, target_faces, face_normals, 1e-4 * diag)
        b = b[~inside]
    d_ab = points_to_mesh_distance(a, target_vertices, target_faces) / diag
    d_ba = points_to_mesh_distance(b, registered, t.faces) / diag
    T = t.acap.deformation_gradients(registered)
    inverted = count_inverted(registered, T)
    det = np.linalg.det(T)
    if box is not None:
        det = det / np.linalg.det(box.rotation * (box.size * 2.0))
    to_part = np.linalg.norm(np.ptp(registered, axis=0)) / diag  # round trips over the part's diagonal
    round_trip = acap_round_trip(registered) * to_part
    fits_round_trip = acap_round_trip(registered, encoding="reference") * to_part
    return {
        "chamfer_mean": float(0.5 * (d_ab.mean() + d_ba.mean())),
        "chamfer_mean_sq": float(0.5 * ((d_ab**2).mean() + (d_ba**2).mean())),
        "hausdorff": float(max(d_ab.max(), d_ba.max())),
        "inverted_triangles": int(inverted),
        "min_det": float(det.min()),
        "folded": bool(inverted > 0 or det.min() <= 0),
        "acap_roundtrip_mean": float(round_trip.mean()),
        "acap_roundtrip_max": float(round_trip.max()),
        "acap_fits_roundtrip_max": float(fits_round_trip.max()),
        "diagonal": diag,
        "samples": int(samples),
        "inside_samples": int(inside.sum()),
    }


def _pieces(faces, count):
    """How many pieces (connected through shared vertices) ``faces`` over ``count`` vertices form."""
    faces = np.asarray(faces, dtype=np.int64)
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(faces.size), (rows, faces.ravel())), shape=(len(faces), count))
    return connected_components(incidence @ incidence.T, directed=False)[0]


def _inside_material(points, normals, vertices, faces, face_normals, offset):
    """``(k,) bool``: points on a part whose outward side lies inside its material: the
    generalised winding number (libigl's fast winding number, over the faces wound along
    ``face_normals``, the outward ones) above 1/2 at ``offset`` along their ``normals``.
    On the boundary of the union of closed pieces that side is outside (about 0); on a
    face inside the union (a piece's face within another piece) it is inside (about 1);
    beside an open sheet it is about -1/2."""
    import igl

    flip = np.einsum("ij,ij->i", _face_normals(vertices, faces), face_normals) < 0
    oriented = np.where(flip[:, None], faces[:, ::-1], faces).astype(np.int64)
    probes = np.asarray(points, dtype=np.float64) + offset * normals
    return igl.fast_winding_number(np.ascontiguousarray(vertices, dtype=np.float64), oriented, probes) > 0.5


def acap_round_trip(registered, encoding="bounded"):
    """Per-vertex distance ``(5402,)`` between a registered template and the decode of its
    ACAP features (encode, then decode about the same centre), over the registered
    template's bounding-box diagonal.

    ``encoding`` (:data:`acapkit.geometry.acap.ENCODINGS`): ``"bounded"`` (default; what
    ``acapkit preprocess`` writes) is within :data:`acapkit.geometry.acap.ROUND_TRIP_TOLERANCE`
    unless its correction would reflect a gradient. ``"reference"``, the authors'
    one-ring fits, measures how much of the shape they carry back: exact (1e-10) for
    similarity transforms, about 1e-4 on smooth parts, about an edge length at a sharp
    crease, and large where a fold gives a vertex a reflected feature. ``"exact"``:
    1e-13 unless its system cannot be solved.
    """
    t = get_template()
    x = np.asarray(registered, dtype=np.float64)
    return acap.round_trip(acap.encode(t.vertices, t.faces, x, encoding=encoding), x, reference=t)


def count_inverted(registered, gradients=None):
    """Faces of a registered template folded over against their neighbourhood, an int.

    A face is inverted when its normal and the template face's normal carried by the
    mean deformation gradient of its corners (``cof(T) n``) point apart.
    """
    return int(_inverted_faces(registered, gradients).sum())


def _inverted_faces(registered, gradients=None):
    """``(10800,) bool``: the faces :func:`count_inverted` counts."""
    t = get_template()
    T = t.acap.deformation_gradients(registered) if gradients is None else gradients
    cof = acap.cofactors(T[t.faces].mean(axis=1))
    predicted = np.einsum("fij,fj->fi", cof, _face_normals(t.vertices, t.faces))
    return np.einsum("fi,fi->f", predicted, _face_normals(registered, t.faces)) <= 0


def outward_normals(vertices, faces, frame):
    """Unit face normals turned to point out of the part, ``(m, 3)``.

    Part meshes are often wound inconsistently. Each connected piece whose winding is
    consistent keeps its relative orientation and is flipped as a whole: by its signed
    volume if it is closed, else by an area-weighted vote against the outward normal of
    the nearest face of the part's box; faces of inconsistently wound pieces vote one
    by one.

    Parameters
    ----------
    vertices : (n, 3) float       the part, centred on its box
    faces : (m, 3) int
    frame : ((3, 3) float, (3,) float)   the box's rotation and size in these units
    """
    import trimesh

    rotation, size = frame
    normals = _face_normals(vertices, faces)
    tri = vertices[faces]
    area = topology.face_areas(vertices, faces)
    # the box face outward normal nearest each face centroid (in box units)
    local = (tri.mean(axis=1) @ rotation) / np.maximum(size / 2.0, 1e-12)
    axis = np.argmax(np.abs(local), axis=1)
    box_normal = rotation[:, axis].T * np.sign(local[np.arange(len(local)), axis])[:, None]
    vote = np.einsum("ij,ij->i", normals, box_normal) * area
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pieces = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    sign = np.sign(vote)
    for piece in pieces:
        sub = trimesh.Trimesh(vertices, faces[piece], process=False)
        if not sub.is_winding_consistent:
            continue  # face-by-face votes
        if sub.is_watertight:
            signed = np.einsum("ij,ij->", tri[piece, 0], topology.cross(tri[piece, 1], tri[piece, 2]))
            sign[piece] = 1.0 if signed >= 0 else -1.0
        else:
            sign[piece] = 1.0 if vote[piece].sum() >= 0 else -1.0
    return normals * np.where(sign == 0, 1.0, sign)[:, None]


def _untangle(x, level, project, max_steps=30, rings=3):
    """Relax fold-overs: Laplacian-smooth the vertices around folded faces
    (:func:`_folded_faces`, and ``rings`` rings beyond), re-project them onto the target,
    until none is left.

    Returns the relaxed vertices and the number of steps taken (0: nothing to do).
    """
    faces = level.faces
    bad = _folded_faces(level, x)
    for step in range(max_steps):
        if not bad.any():
            return x, step
        region = np.zeros(len(x), dtype=bool)
        region[faces[bad].ravel()] = True
        for _ in range(rings):
            region |= (level.neighbors @ region.astype(np.float64)) > 0
        idx = np.flatnonzero(region)
        smooth = (level.neighbors[idx] @ x) / level.degree[idx, None]
        x = x.copy()
        x[idx] = project(smooth)
        if step + 1 < max_steps:
            near = _faces_near(level, region)
            bad = _folded_faces(level, x) if 2 * len(near) > len(faces) else _folded_faces(level, x, near, bad)
    return x, max_steps


def _closest_on_template(level, x, points, min_gap):
    """Closest template-surface points to those ``points`` farther than ``min_gap``.

    The candidates are the faces around each point's nearest template vertex.

    Returns
    -------
    W : (k, n) sparse   barycentric weights of the closest points of the far points
    far : (k,) int      which of ``points`` they are
    """
    gap, vertex = cKDTree(x).query(points)
    far = np.flatnonzero(gap > min_gap)
    if len(far) == 0:
        return None, far
    cand = level.vertex_faces[vertex[far]]  # (k, w), -1 padded
    rows, cols = np.nonzero(cand >= 0)  # every (point, candidate face) pair, in one call
    faces = cand[rows, cols]
    c = closest_points_on_triangles(points[far][rows], x[level.faces[faces]])
    d = np.full(cand.shape, np.inf)
    d[rows, cols] = np.einsum("ij,ij->i", c - points[far][rows], c - points[far][rows])
    pick = np.argmin(d, axis=1)  # the first of equals, as a sequential scan
    best = cand[np.arange(len(far)), pick]
    at = np.full(cand.shape, -1, dtype=np.int64)
    at[rows, cols] = np.arange(len(rows))
    best_c = c[at[np.arange(len(far)), pick]]
    bary = _barycentric(best_c, x[level.faces[best]])
    rows = np.repeat(np.arange(len(far)), 3)
    W = sp.csr_matrix((bary.ravel(), (rows, level.faces[best].ravel())), shape=(len(far), len(x)))
    return W, far


def _barycentric(p, tri):
    """Barycentric coordinates ``(k, 3)`` of points ``(k, 3)`` in triangles ``(k, 3, 3)``."""
    v0, v1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    v2 = p - tri[:, 0]
    d00, d01, d11 = (np.einsum("ij,ij->i", a, b) for a, b in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    denom = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    b1 = (d11 * d20 - d01 * d21) / denom
    b2 = (d00 * d21 - d01 * d20) / denom
    return np.clip(np.stack([1.0 - b1 - b2, b1, b2], axis=1), 0.0, 1.0)


def _face_normals(vertices, faces):
    tri = vertices[faces]
    n = topology.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


class _SampleDistance:
    """Symmetric mean nearest-neighbour distance between placed vertices and up to
    ``probes`` of the target samples (vertices to samples and back): how well a
    placement covers the part, cheaply."""

    def __init__(self, samples, probes=3000):
        self.probe = samples[:: max(1, len(samples) // probes)]
        self.tree = cKDTree(self.probe)

    def __call__(self, x):
        return 0.5 * (self.tree.query(x)[0].mean() + cKDTree(x).query(self.probe)[0].mean())

    def uncovered(self, x, percentile=99.0):
        """How far the samples farthest from the placed vertices ``x`` are: a percentile of
        the samples' distances to their nearest vertex."""
        return float(np.percentile(cKDTree(x).query(self.probe)[0], percentile))


#: A bent start must leave no sample much farther from it than the box does: its 99th
#: percentile sample-to-vertex distance at most this times the box's (measured: 0.7-1.0 on
#: the bent parts, 4.4 on a T, whose centre curve runs through two of its three arms).
COVERAGE = 1.5


def _start(samples, rotation, size, B, distance, ratio, reflex=lambda: False):
    """The first level's placement: the template in the box, bent along the part, or
    following the part's profile.

    The bent placement (:func:`_bent_placement`) is taken when its ``distance`` to the
    part (a :class:`_SampleDistance`) is below ``ratio`` times the straight box's and it
    covers the part about as well as the box (:data:`COVERAGE`), so straight parts keep
    the box start. Where it is closer but leaves part of the part uncovered (a branching
    part: a T), the box following the part's cross-sections along one of its axes
    (:func:`_profile_placement`) is tried under the same tests, and must not fold. Where
    the bent placement covers the part but the part has a sharp concave edge (``reflex()``,
    asked only then: an L's inner corner, which the bent placement rounds off, as it
    rounds the outer one), the profile is tried too, and taken where it is also closer
    than the bent placement: its 160 slabs' extents eroded by one slab, along the axis
    whose profile runs least sideways (the L's leg: 1.7 times its height against 2.0
    along the arm; the rows that run along the profile's step crowd on the side that does
    not step, and fewer crowd there). With 240 slabs (a 1.25 mm step instead of 1.9 mm)
    the crowded rows' gradients kept a determinant of about 2e-3, which the bounded
    encoding's correction would turn inside out, so the L-corner's round trip came to
    5-7e-3 at five sampling seeds of eight (2.5e-3, the tolerance, at every one now); the
    closer axis is a matter of 1-3% and changes with the seed.

    Returns
    -------
    place : callable   template-level vertices ``(n, 3)`` -> placed ``(n, 3)``
    name : str         "box", "bent" or "profile"
    """

    def placed(p):
        return p @ B.T

    if not ratio > 0:
        return placed, "box"
    bent = _bent_placement(samples, rotation, size)
    if bent is None:
        return placed, "box"
    t = get_template().vertices
    box, curved = placed(t), bent(t)
    box_distance, box_uncovered = distance(box), distance.uncovered(box)
    bent_distance = distance(curved)
    if not bent_distance < ratio * box_distance:
        return placed, "box"
    if distance.uncovered(curved) <= COVERAGE * box_uncovered:
        if reflex():
            profile = _closest_profile(
                samples, rotation, size, distance, bent_distance, box_uncovered, True, sections=160, erode=1
            )
            if profile is not None:
                return profile, "profile"
        return bent, "bent"
    profile = _closest_profile(samples, rotation, size, distance, ratio * box_distance, box_uncovered)
    return (placed, "box") if profile is None else (profile, "profile")


def _closest_profile(samples, rotation, size, distance, limit, box_uncovered, shortest=False, **profile):
    """The closest of the three axes' (relaxed) profile placements
    (:func:`_profile_placement` with ``profile``'s settings) whose ``distance`` is below
    ``limit``, which covers the part about as well as the box (:data:`COVERAGE`) and folds
    nothing; None where none does. ``shortest``: of those, the one whose profile runs
    least sideways (its arc length over its height) instead of the closest."""
    t = get_template().vertices
    best, best_key = None, np.inf
    for axis in range(3):
        raw = _profile_placement(samples, rotation, size, axis, **profile)
        placement = _relaxed(raw)
        x = placement(t)
        d = distance(x)
        key = raw.arc if shortest else d
        if d < limit and key < best_key and distance.uncovered(x) <= COVERAGE * box_uncovered:
            if not _folded_faces(_level(30), x).any():
                best, best_key = placement, key
    return best


def _relaxed(place):
    """A placement whose folded faces' vertices are smoothed until none is folded
    (:func:`_untangle` with no rings and no projection: the profile's reflex corners fold
    the one-rings of the box's edge vertices there, 24 faces on the T, which three steps
    undo; with the untangle's three rings and re-projection onto the samples' planes they
    became 162)."""

    def placed(p):
        level = _level(int(round(np.sqrt((len(p) - 2) / 6.0))))  # 6 s^2 + 2 vertices
        return _untangle(place(p), level, lambda q: q, rings=0)[0]

    return placed


def _profile_placement(samples, rotation, size, axis, sections=240, passes=0, grid=2001, erode=0):
    """The box following the part's cross-sections along one of its axes, as a placement
    function: the samples are cut into ``sections`` equal slabs across ``axis``, each
    slab's extent along the box's other two axes taken (and smoothed over neighbouring
    slabs by ``passes`` of a 1/4, 1/2, 1/4 filter), and the template's cross-sections
    stretched onto the extents (interpolated linearly between slab centres). The
    template's rows go along ``axis`` by the **arc length of the profile** (the height and
    the fastest-moving extent bound together, on ``grid`` heights), not by height: where
    the part widens abruptly (under a T's bar) the profile runs across, and the box's sides
    get rows there to cover the underside, instead of one row gap spanning it. Across
    ``axis`` each cross-section is an axis-aligned scaling, so the map keeps every face's
    orientation where it is smooth; at reflex corners the box's edge vertices fold
    (:func:`_relaxed` smooths them).

    A slab's extent is its samples' widest, so a step in the profile (a face across
    ``axis``) lands up to one slab into the narrower side: the L's arm top lies exactly
    on a slab boundary (4/30 of the height at 240 slabs), all its samples fall into the
    first slab of the leg, and the arm came out a slab (1.25 mm) too high, its rows
    interpolated up to 1.9 mm above it. ``erode`` passes take each slab's extent no wider
    than the narrower of its neighbours' (the min filter on the upper extents, the max
    on the lower), which puts such a step back between the two slabs it lies between (the
    reflex-edge start, :func:`_start`; the T's start keeps 0).

    Parameters
    ----------
    samples : (s, 3) float   the part's surface samples, in the box-centred frame
    rotation, size           the box's axes (columns) and edge lengths in that frame
    axis : int               which box axis to follow the part along
    """
    local = samples @ rotation
    half = 0.5 * size[axis]
    others = [i for i in range(3) if i != axis]
    slab = np.clip(((local[:, axis] + half) / (2.0 * half) * sections).astype(np.int64), 0, sections - 1)
    used = np.unique(slab)
    lo = np.array([local[slab == k][:, others].min(axis=0) for k in used])
    hi = np.array([local[slab == k][:, others].max(axis=0) for k in used])
    for _ in range(erode):  # each slab's extent no wider than its neighbours' (below)
        lo[1:-1] = np.maximum(lo[1:-1], np.maximum(lo[:-2], lo[2:]))
        hi[1:-1] = np.minimum(hi[1:-1], np.minimum(hi[:-2], hi[2:]))
    lo, hi = _smooth_rows(lo, passes), _smooth_rows(hi, passes)
    centres = np.concatenate([[-half], -half + (used + 0.5) * (2.0 * half / sections), [half]])
    lo, hi = np.vstack([lo[:1], lo, lo[-1:]]), np.vstack([hi[:1], hi, hi[-1:]])

    height = np.linspace(-half, half, grid)
    moves = [np.abs(np.diff(np.interp(height, centres, e[:, n]))) for e in (lo, hi) for n in range(2)]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(height), np.max(moves, axis=0)))])

    def place(p):
        q = np.empty_like(p)
        u = (p[:, axis] + HALF_EXTENT) / (2.0 * HALF_EXTENT)
        q[:, axis] = np.interp(u * arc[-1], arc, height)
        for n, o in enumerate(others):
            a, b = np.interp(q[:, axis], centres, lo[:, n]), np.interp(q[:, axis], centres, hi[:, n])
            q[:, o] = a + (p[:, o] + HALF_EXTENT) / (2.0 * HALF_EXTENT) * (b - a)
        return q @ rotation.T

    place.arc = float(arc[-1] / (2.0 * half))  # 1: the profile never runs sideways
    return place


def _smooth_rows(rows, passes):
    """``rows`` ``(k, d)`` after ``passes`` of the 1/4, 1/2, 1/4 filter, the two end rows kept."""
    rows = rows.copy()
    for _ in range(passes):
        rows[1:-1] = 0.25 * rows[:-2] + 0.5 * rows[1:-1] + 0.25 * rows[2:]
    return rows


def _bent_placement(samples, rotation, size, points=1500, sections=16, k=8):
    """The box bent along the part's centre curve, as a placement function, or None.

    The centre curve is found spectrally: the Fiedler vector of a k-nearest-neighbour
    graph over ``points`` samples orders an elongated part from one end to the other
    (its level sets are cross-sections, even round a bend or an L's corner), and the
    centroids of ``sections`` equal-count slices of that order, lightly smoothed and
    extended to the extreme samples at both ends, give a polyline. The box's longest
    axis is mapped along it by arc length, its other two axes along a frame
    parallel-transported from the box's (so a straight part gets its box back, and a
    planar bend keeps the axis normal to its plane), scaled to the median cross-section
    half extents. Positions and frames are interpolated linearly between polyline
    vertices, so the placement is continuous and, where the curve bends less than the
    cross-section is wide, free of fold-overs.

    Parameters
    ----------
    samples : (s, 3) float       the part's surface samples (normalised frame)
    rotation : (3, 3) float      the box's axes (columns)
    size : (3,) float            its edge lengths in the same units

    Returns
    -------
    callable or None
      template-level vertices (a cube ``[-0.25, 0.25]^3``) ``(n, 3)`` -> ``(n, 3)``; None
      where the samples' graph is disconnected or the spectral order is not usable.
    """
    P = samples[:: max(1, len(samples) // points)]
    m = len(P)
    if m < 4 * sections or m <= k:
        return None
    _, nearest = cKDTree(P).query(P, k=k + 1)
    W = sp.csr_matrix((np.ones(m * k), (np.repeat(np.arange(m), k), nearest[:, 1:].ravel())), shape=(m, m))
    W = W.maximum(W.T)
    if connected_components(W, directed=False)[0] != 1:
        return None
    degree = sp.diags(np.asarray(W.sum(axis=1)).ravel()).tocsc()
    a = int(np.argmax(size))
    axis = rotation[:, a]
    ramp = P @ axis  # each sample's position along the box's long axis
    try:  # generalised Fiedler vector: L f = lambda D f, second smallest; ARPACK's own start
        # vector is random and advances from call to call, so the same part registered twice
        # in one process differed by 1e-6 (the ramp along the box's long axis is fixed)
        values, vectors = spla.eigsh((degree - W).tocsc(), k=2, M=degree, sigma=-1e-6, which="LM", v0=ramp)
    except (spla.ArpackError, RuntimeError):
        return None
    fiedler = vectors[:, np.argsort(values)[1]]
    if ramp @ (fiedler - fiedler.mean()) < 0:
        fiedler = -fiedler  # the curve runs from the box's -axis end to its +axis end
    section = np.empty(m, dtype=np.int64)
    section[np.argsort(fiedler, kind="stable")] = np.arange(m) * sections // m
    count = np.bincount(section, minlength=sections)
    c = np.stack([np.bincount(section, P[:, i], sections) for i in range(3)], axis=1) / count[:, None]
    c = _smooth_rows(c, 2)
    t0, t1 = _unit(c[1] - c[0]), _unit(c[-1] - c[-2])
    e0 = max(0.0, -float(((P[section == 0] - c[0]) @ t0).min()))
    e1 = max(0.0, float(((P[section == sections - 1] - c[-1]) @ t1).max()))
    c = np.vstack([c[0] - e0 * t0, c, c[-1] + e1 * t1])
    seg = np.diff(c, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if not (seg_len > 0).all():
        return None
    arclen = np.concatenate([[0.0], np.cumsum(seg_len)])
    tangent = seg / seg_len[:, None]
    vertex_tangent = np.vstack([tangent[:1], [_unit(t) for t in tangent[:-1] + tangent[1:]], tangent[-1:]])
    frames = [_min_rotation(axis, vertex_tangent[0])]
    for i in range(1, len(vertex_tangent)):
        frames.append(_min_rotation(vertex_tangent[i - 1], vertex_tangent[i]))
    if any(f is None for f in frames):
        return None  # the curve turns back on itself
    frames = np.array(frames)
    frames[0] = frames[0] @ rotation
    for i in range(1, len(frames)):
        frames[i] = frames[i] @ frames[i - 1]
    # cross-section half extents: each curve vertex's largest sample offsets, the median
    others = [i for i in range(3) if i != a]
    near = cKDTree(c).query(P)[1]
    local = np.einsum("nji,nj->ni", frames[near], P - c[near])[:, others]
    extent = np.zeros((len(c), 2))
    np.maximum.at(extent, near, np.abs(local))
    half = np.median(extent[np.bincount(near, minlength=len(c)) > 0], axis=0)

    def place(p):
        s = np.clip((p[:, a] + HALF_EXTENT) / (2.0 * HALF_EXTENT), 0.0, 1.0) * arclen[-1]
        i = np.clip(np.searchsorted(arclen, s, side="right") - 1, 0, len(seg) - 1)
        u = ((s - arclen[i]) / seg_len[i])[:, None]
        frame = (1.0 - u)[:, :, None] * frames[i] + u[:, :, None] * frames[i + 1]
        q = np.zeros_like(p)
        q[:, others] = p[:, others] / HALF_EXTENT * half
        return c[i] + u * seg[i] + np.einsum("nij,nj->ni", frame, q)

    return place


def _min_rotation(a, b):
    """The rotation ``(3, 3)`` taking unit ``a`` to unit ``b`` about ``a x b``; None if opposite."""
    v = np.cross(a, b)
    cos = float(a @ b)
    if cos < -1.0 + 1e-9:
        return None
    K = rotations.skew(v)
    return np.eye(3) + K + K @ K / (1.0 + cos)


def _unit(v):
    return v / max(float(np.linalg.norm(v)), 1e-300)
