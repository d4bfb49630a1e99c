"""Geometry-core figures: template caches, encode, decode, batched decode, consistency, OBB.

Run: python benchmarks/bench_geometry.py [--parts 1000] [--rounds 5] [--results DIR | --no-results]
Prints each figure beside the baseline it is compared with, and the ratio, from one run,
and writes them to benchmarks/results/geometry.json.
Single-threaded (BLAS and OpenMP pinned to one thread before numpy loads).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit.geometry import (
    acap,  # noqa: E402
    rotations,
)
from acapkit.geometry import boxes as obb
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import Template, box_mesh  # noqa: E402


def best_of(fn, repeat=20):
    """Best wall time of ``repeat`` calls, seconds (the least disturbed run)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def timed(fn):
    """``(cpu seconds, wall seconds, kernel seconds)`` of one call.

    CPU time of this process (user and kernel) is the figure to read on a shared machine:
    other processes' load stretches the wall time but not it (cache contention still
    shows). The kernel share is mostly first-touch page faults of fresh large arrays,
    which on the development VM cost up to 0.3 s per 130 MB where the host took the freed pages back
    (virtio-balloon free page reporting)."""
    before, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    fn()
    after = resource.getrusage(resource.RUSAGE_SELF)
    kernel = after.ru_stime - before.ru_stime
    return after.ru_utime - before.ru_utime + kernel, time.perf_counter() - wall, kernel


def interleaved(fns, rounds):
    """Best ``(cpu, wall, kernel)`` of each function over ``rounds`` rounds that call them in turn
    (a baseline and the new code see the same load)."""
    best = [(np.inf, np.inf, np.inf)] * len(fns)
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            best[i] = min(best[i], timed(fn))
    return best


def _rss():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def decode_superlu(ref, features, chunk=8):
    """Baseline: the decode before the batched path (340k-entry rhs operator, SuperLU
    solves of 4 columns at a time), positions re-centred on the template's."""
    out = np.empty(features.shape[:2] + (3,))
    n = features.shape[1]
    for lo in range(0, len(features), chunk):
        T = acap.deformation_from_features(features[lo : lo + chunk])
        p = ref.solve(ref.rhs(T)).reshape(n, -1, 3).transpose(1, 0, 2)
        out[lo : lo + chunk] = p - p.mean(axis=1, keepdims=True) + ref.vertices.mean(axis=0)
    return out


def _rotations_before(channels):
    """Rodrigues as the numpy decode had it before float32 work (float64, a ``maximum``)."""
    wx, wy, wz = -channels[2], channels[1], -channels[0]
    t = np.sqrt(wx * wx + wy * wy + wz * wz)
    s = np.sin(0.5 * t)
    inv_t = 1.0 / np.maximum(t, 1e-300)
    a = 2.0 * s * np.cos(0.5 * t) * inv_t
    b = 2.0 * (s * inv_t) ** 2
    w, bw = (wx, wy, wz), (b * wx, b * wy, b * wz)
    R = np.empty((3, 3) + wx.shape)
    for i in range(3):
        for j in range(i, 3):
            np.multiply(bw[i], w[j], out=R[i, j])
            R[j, i] = R[i, j]
        R[i, i] += 1.0 - 2.0 * s * s
    aw = (a * wx, a * wy, a * wz)
    for i, j, c in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
        sign = 1.0 if (i, j) == (0, 2) else -1.0
        R[i, j] += sign * aw[c]
        R[j, i] -= sign * aw[c]
    return R


def decode_numpy_before(ref, features, chunk=4):
    """Baseline: the numpy decode before this change (float64 throughout, parts outermost
    ``(9, k, n)``, ``T`` written transposed for :attr:`rhs_blocks`, columns (part, x))."""
    k_all, n = features.shape[:2]
    out = np.empty((k_all, n, 3))
    mean = np.full(n, 1.0 / n)
    for lo in range(0, k_all, chunk):
        part = features[lo : lo + chunk]
        assert np.isfinite(part).all()
        k = len(part)
        f = np.empty((9, k, n))
        f[...] = np.transpose(part, (2, 0, 1))
        T = np.empty((k, 3, 3, n))
        S = f[[3, 4, 5, 4, 6, 7, 5, 7, 8]].reshape(3, 3, k, n)
        np.einsum("xz...,zy...->xy...", _rotations_before(f), S, out=T.transpose(1, 2, 0, 3))
        b = ref.rhs_blocks @ T.reshape(3 * k, 3 * n).T
        p = np.empty((n, 3 * k))
        p[0] = 0.0
        ref.solve_pinned(b[1:], out=p[1:])
        p = p.reshape(n, k, 3)
        shift = ref.vertices.mean(axis=0) - (mean @ p.reshape(n, 3 * k)).reshape(k, 3)
        np.add(p.transpose(1, 0, 2), shift[:, None, :], out=out[lo : lo + k])
    return out


def decode_torch_before(decoder, features):
    """Baseline: the no-gradient torch decode before this change: chunks of
    ``decoder.chunk`` parts, ``T`` from acapkit's numpy kernels, then the torch module's
    own right-hand-side product, pinned solve and re-centring, concatenated."""
    import torch

    from dsgnet.nn.acap_decode import _PinnedSolve

    out = []
    for lo in range(0, len(features), decoder.chunk):
        x = features[lo : lo + decoder.chunk]
        B, n = x.shape[:2]
        T = torch.from_numpy(acap.batch_gradient_entries(x.numpy())).reshape(9 * n, B)
        p = _PinnedSolve.apply(decoder._rhs(T).reshape(n, 3 * B), decoder)
        target = decoder.reference_mean.to(p).expand(B, 3)
        p = p + (target.T.reshape(1, 3 * B) - p.mean(dim=0, keepdim=True))
        out.append(p.reshape(n, 3, B).permute(2, 0, 1))
    return torch.cat(out)


def encode_per_vertex(reference, faces, deformed):
    """Baseline: the reference algorithm written as a loop over one-rings, as in the C++."""
    ref = acap.ACAPReference(reference, faces)
    neighbours = [[] for _ in range(len(reference))]
    for (i, j), w in zip(ref.edges, np.sqrt(acap.sexp(ref.cot))):
        neighbours[i].append((j, w))
        neighbours[j].append((i, w))
    n_ref, n_def = ref.normal_rows, ref._normal_rows(deformed)
    out = np.empty((len(reference), 9))
    for i, ring in enumerate(neighbours):
        js = np.array([j for j, _ in ring])
        w = np.sqrt(np.array([w for _, w in ring]))[:, None]
        A = np.vstack([w * (reference[i] - reference[js]), n_ref[i]])
        B = np.vstack([w * (deformed[i] - deformed[js]), n_def[i]])
        Tt, *_ = np.linalg.lstsq(A, B, rcond=None)
        U, s, Vt = np.linalg.svd(Tt.T)
        if np.linalg.det(U @ Vt) < 0:
            U[:, 2] *= -1
            s[2] *= -1
        R = U @ Vt
        axis, theta = rotations.matrix_to_axis_angle(R[None])
        out[i] = acap.pack_features(axis * theta[:, None], ((Vt.T * s) @ Vt)[None])[0]
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", type=int, default=1000, help="parts in the batched decode")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds of each batched decode")
    add_options(parser)
    args = parser.parse_args()
    rows = []

    print("== template caches (one-time, per process)")
    t = time.perf_counter()
    v, f = box_mesh()
    template = Template(v, f)
    t_mesh = time.perf_counter() - t
    t = time.perf_counter()
    ref = template.acap
    t_ref = time.perf_counter() - t
    t = time.perf_counter()
    solver = ref.solver
    t_factor = time.perf_counter() - t
    rss, t = _rss(), time.perf_counter()
    ref.cholesky
    t_chol, chol_mib = time.perf_counter() - t, (_rss() - rss) / 2**20
    print(f"  mesh {t_mesh * 1e3:.1f} ms, encode moments + operators {t_ref * 1e3:.1f} ms, "
          f"LU factorisation {t_factor * 1e3:.1f} ms, factor memory {ref.factor_nbytes() / 2**20:.2f} MiB "
          f"(dense inverse would be {(len(v) - 1) ** 2 * 8 / 2**20:.0f} MiB); Cholesky (cholespy) "
          f"{t_chol * 1e3:.1f} ms, {chol_mib:.1f} MiB (process RSS growth)")  # fmt: skip
    rows += [
        figure("template: encode moments + operators", t_ref * 1e3, "ms"),
        figure("template: LU factorisation", t_factor * 1e3, "ms"),
        figure("template: Cholesky factorisation", t_chol * 1e3, "ms"),
        figure("template: LU factor memory", ref.factor_nbytes() / 2**20, "MiB",
               baseline=(len(v) - 1) ** 2 * 8 / 2**20, baseline_name="dense inverse"),
    ]  # fmt: skip

    bar = v * np.array([0.3, 2.0, 0.3])
    part = deform.twist(deform.bend(deform.taper(bar, 0.6), 0.8, toward=2), 3.0)

    print("== encode one part (5402 vertices), single thread")
    t_enc = best_of(lambda: acap.encode(part, (v, f), encoding="reference"))
    t_loop = best_of(lambda: encode_per_vertex(v, f, part), repeat=2)
    same = np.abs(encode_per_vertex(v, f, part)[:, 3:] - acap.encode(part, (v, f), encoding="reference")[:, 3:]).max()
    print(f"  vectorised encode  {t_enc * 1e3:7.2f} ms   (target <= 20 ms)")
    print(f"  per-vertex loop    {t_loop * 1e3:7.2f} ms   baseline, same S to {same:.1e}")
    print(f"  speed-up           {t_loop / t_enc:7.1f} x")
    rows.append(figure("encode one part (5402 vertices)", t_enc * 1e3, "ms", baseline=t_loop * 1e3,
                       baseline_name="per-vertex loop", target=20.0))  # fmt: skip

    print("== corrected encodings: the fits corrected to decode back (acap.encode(..., encoding=...)), single thread")
    sheet = v * np.array([2.0, 2.0, 0.02])  # a thin sheet folded 90 degrees along a vertex row
    top = sheet[:, 1] > 0
    sheet[top] = sheet[top] @ rotations.exp_so3(np.array([np.pi / 2, 0.0, 0.0])).T
    for name, x in (("bent, tapered, twisted bar", part), ("folded sheet", sheet)):
        t_plain = best_of(lambda x=x: acap.encode(x, (v, f), encoding="reference"), repeat=3)
        trip_plain = acap.round_trip(acap.encode(x, (v, f), encoding="reference"), x).max()
        print(f"  {name}: one-ring fits {t_plain * 1e3:5.1f} ms, round trip max {trip_plain:.1e} of the diagonal")
        for encoding in ("bounded", "exact"):
            t = best_of(lambda x=x, e=encoding: acap.encode(x, (v, f), encoding=e), repeat=3)
            trip = acap.round_trip(acap.encode(x, (v, f), encoding=encoding), x).max()
            print(f"    {encoding:8s} {t * 1e3:6.1f} ms ({t / t_plain:4.1f}x the fits), round trip max {trip:.1e}")
            rows += [
                figure(f"{encoding} encode, {name}", t * 1e3, "ms", baseline=t_plain * 1e3, baseline_name="the fits"),
                figure(f"{encoding} encode round trip max, {name}", trip, "of diagonal", baseline=trip_plain,
                       baseline_name="the fits"),
            ]  # fmt: skip

    print("== decode one part, after the factorisation, single thread")
    features = acap.encode(part, (v, f), encoding="reference")
    rhs = np.ascontiguousarray(ref.rhs(acap.deformation_from_features(features)[None])[1:])
    rhs_batch = np.ascontiguousarray(np.tile(rhs, (1, 4)))
    out_batch = np.empty_like(rhs_batch)
    t_dec = best_of(lambda: acap.decode(features))
    t_floor = best_of(lambda: solver.solve(rhs))
    t_chol = best_of(lambda: ref.solve_pinned(rhs, backend="cholesky"))
    print(f"  decode             {t_dec * 1e3:7.2f} ms   (target <= 3 ms)")
    print(f"  one pair of triangular solves (3 right-hand sides): SuperLU {t_floor * 1e3:.2f} ms, "
          f"Cholesky {t_chol * 1e3:.2f} ms -> decode / Cholesky solve = {t_dec / t_chol:.2f}")  # fmt: skip
    rows.append(figure("decode one part", t_dec * 1e3, "ms", target=3.0))

    print(f"== batched decode of {args.parts} parts (CPU seconds of this process, wall and kernel seconds in brackets; "
          f"best of {args.rounds} rounds, new and baseline interleaved)")  # fmt: skip
    batch = np.repeat(features[None], args.parts, axis=0)
    batch[:, :, :3] *= np.linspace(0.2, 1.0, args.parts)[:, None, None]  # distinct parts
    batch = batch.astype(np.float32)  # as stored in shards
    batch64 = batch.astype(np.float64)
    # baseline: one vertex of every part turned 3.2 rad, past the Taylor polynomials' 3.16,
    # sends every chunk through float64 sin and cos (the decode before they came in)
    batch64_trig = batch64.copy()
    batch64_trig[:, 0, :3] = [3.2, 0.0, 0.0]
    diag = np.linalg.norm(np.ptp(part, axis=0))
    f32, before, f64, trig = interleaved(
        [
            lambda: acap.decode(batch),
            lambda: decode_numpy_before(ref, batch),
            lambda: acap.decode(batch64),
            lambda: acap.decode(batch64_trig),
        ],
        args.rounds,
    )
    superlu = timed(lambda: decode_superlu(ref, batch))
    same = np.abs(acap.decode(batch[:16]) - decode_numpy_before(ref, batch[:16])).max() / diag
    same64 = np.abs(acap.decode(batch64[:16]) - decode_numpy_before(ref, batch64[:16])).max() / diag
    same_lu = np.abs(acap.decode(batch64[:16]) - decode_superlu(ref, batch[:16])).max() / diag
    peaks = []
    for fn in (acap.decode, lambda f: decode_numpy_before(ref, f)):
        tracemalloc.start()
        fn(batch[:64])
        peaks.append(tracemalloc.get_traced_memory()[1] / 2**20)
        tracemalloc.stop()
    operators = sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes
                    for m in (ref.rhs_by_vertex_as(np.float32), ref.rhs_by_vertex_as(np.float64)))  # fmt: skip

    def per_part(timing):
        cpu, wall, kernel = (x / args.parts * 1e3 for x in timing)
        return f"{cpu:.3f} ms/part ({wall:.3f}; kernel {kernel:.3f})"

    print(f"  numpy float32        {per_part(f32)}   (target <= 0.7) T = R S and the right-hand sides in "
          f"float32, the solve in float64; {same:.1e} of the diagonal from the float64 decode")  # fmt: skip
    print(f"  numpy float32 before {per_part(before)}   baseline: float64 throughout, parts outermost, "
          f"T transposed for the 24k-entry rhs_blocks; ratio {before[0] / f32[0]:.2f}")  # fmt: skip
    print(f"  numpy float64        {per_part(f64)}   float64 features: float64 throughout, "
          f"same result as before to {same64:.1e} of the diagonal; ratio to before {before[0] / f64[0]:.2f}")  # fmt: skip
    print(f"  numpy float64 trig   {per_part(trig)}   baseline: the same with one vertex per part "
          f"at 3.2 rad, so float64 sin and cos, not the Taylor polynomials; ratio {trig[0] / f64[0]:.2f}")  # fmt: skip
    print(f"  numpy, SuperLU       {per_part(superlu)}   older baseline: float64 T, the 340k-entry rhs "
          f"operator and SuperLU 4-column solves; same result to {same_lu:.1e}")  # fmt: skip
    ms = 1e3 / args.parts
    rows += [
        figure("batched decode, numpy float32 (CPU)", f32[0] * ms, "ms/part", baseline=before[0] * ms,
               baseline_name="float64 throughout, before", target=0.7),
        figure("batched decode, numpy float64 (CPU)", f64[0] * ms, "ms/part", baseline=before[0] * ms,
               baseline_name="float64 throughout, before", target=0.7),
        figure("batched decode, numpy float64 (CPU)", f64[0] * ms, "ms/part", baseline=trig[0] * ms,
               baseline_name="float64 sin and cos"),
        figure("batched decode, numpy float32 (CPU)", f32[0] * ms, "ms/part", baseline=superlu[0] * ms,
               baseline_name="SuperLU 4-column solves"),
        figure("batched decode float32 vs float64", same, "of diagonal"),
    ]  # fmt: skip
    t_solve = best_of(lambda: ref.solve_pinned(rhs_batch, out=out_batch), repeat=5) / 4
    print(f"  floor: the Cholesky solve of 4 parts' 12 columns {t_solve * 1e3:.3f} ms/part (wall, best of 5)")
    print(f"  memory: peak {peaks[0]:.1f} MiB of numpy temporaries and output decoding 64 parts "
          f"({peaks[1]:.1f} MiB before; the output alone {64 * len(v) * 3 * 8 / 2**20:.1f} MiB); "
          f"rhs_by_vertex float32 + float64 {operators / 2**20:.1f} MiB, Cholesky factor above")  # fmt: skip
    try:
        import torch

        from dsgnet.nn.acap_decode import ACAPDecoder

        torch.set_num_threads(1)
        decoder = ACAPDecoder()
        for dtype in (torch.float32, torch.float64):
            x = torch.tensor(batch, dtype=dtype)
            with torch.no_grad():
                new, old = interleaved(
                    [lambda x=x: decoder(x), lambda x=x: decode_torch_before(decoder, x)], args.rounds
                )
                same = (decoder(x[:16]) - decode_torch_before(decoder, x[:16])).abs().max().item() / diag
            name = str(dtype)[6:]
            print(f"  torch {name:7s}        {per_part(new)}   CPU, all {args.parts} in one call "
                  "(acapkit's numpy decode, no gradient)")  # fmt: skip
            print(f"  torch {name:7s} before {per_part(old)}   baseline: chunks of {decoder.chunk}, numpy T, "
                  f"torch product, solve and re-centring; same result to {same:.1e} of the diagonal; ratio {old[0] / new[0]:.2f}")  # fmt: skip
            rows.append(figure(f"batched decode, torch {name}, no gradient (CPU)", new[0] * ms, "ms/part",
                               baseline=old[0] * ms, baseline_name=f"chunks of {decoder.chunk}, before"))  # fmt: skip
    except ImportError:
        print("  torch  not installed")

    print("== rotation-log consistency on a bar twisted 0..10 rad (roughness = sum_edges |w_i - w_j|^2)")
    print(f"  {'twist':>6} {'principal':>10} {'greedy v0':>10} {'greedy min':>10} {'ours':>10} {'ours/greedy min':>16}")
    bar2 = v * np.array([0.4, 4.0, 0.4])
    for angle in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 6.5, 7.0, 8.0, 9.0, 10.0):
        R, _ = acap.polar(ref.deformation_gradients(deform.twist(bar2, angle)))
        axis, theta = rotations.matrix_to_axis_angle(R)
        rough = [acap.roughness(w, ref.edges) for w in (
            axis * theta[:, None], acap.greedy_log(axis, theta, ref.edges, root=0),
            acap.greedy_log(axis, theta, ref.edges), acap.consistent_log(axis, theta, ref.edges))]  # fmt: skip
        print(f"  {angle:6.1f} {rough[0]:10.1f} {rough[1]:10.1f} {rough[2]:10.1f} {rough[3]:10.1f} "
              f"{rough[3] / rough[2]:16.3f}")  # fmt: skip
        if angle in (3.0, 6.5, 10.0):
            rows.append(figure(f"rotation-log roughness, bar twisted {angle:g} rad", rough[3], "",
                               baseline=rough[2], baseline_name="greedy, best root"))  # fmt: skip

    print("== OBB: hull-based fit vs the PCA box (StructureNet), volume and time")
    rng = np.random.default_rng(0)
    unit = v / 0.5
    for name, make in (
        ("bent bars", lambda: deform.bend(unit * rng.uniform([0.05, 0.5, 0.05], [0.2, 1.5, 0.2]),
                                          rng.uniform(0, 1.5), toward=2)),
        ("L-brackets", lambda: np.vstack([unit * [0.1, rng.uniform(0.5, 1.0), 0.1],
                                          unit * [rng.uniform(0.4, 0.8), 0.1, 0.1] + [0.3, -0.4, 0.0]])),
        ("uneven sampling", lambda: np.vstack([unit * [1.0, 0.6, 0.1],
                                               rng.uniform(-0.5, 0.5, (4000, 1)) * [[1.0, 0.6, 0.0]]])),
    ):  # fmt: skip
        ratios, times = [], []
        for _ in range(20):
            p = make() @ rotations.exp_so3(rng.normal(size=3)).T
            t = time.perf_counter()
            box = obb.fit_obb(p)
            times.append(time.perf_counter() - t)
            ratios.append(obb.pca_obb(p).volume / box.volume)
        print(f"  {name:16s} PCA volume / hull volume: median {np.median(ratios):.3f}, "
              f"max {np.max(ratios):.3f} (20 shapes); fit {np.median(times) * 1e3:.1f} ms")
        rows += [
            figure(f"OBB volume / PCA box volume, {name} (median of 20)", np.median(1.0 / np.array(ratios)), "",
                   baseline=1.0, baseline_name="PCA box"),
            figure(f"OBB fit, {name} (median of 20)", np.median(times) * 1e3, "ms"),
        ]  # fmt: skip

    path = write_result("geometry", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
