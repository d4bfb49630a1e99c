"""Geometry-core figures: template caches, encode, decode, batched decode, consistency, OBB.

Run: python benchmarks/bench_geometry.py [--parts 1000]
Prints each figure beside the baseline it is compared with, and the ratio, from one run.
Single-threaded (BLAS and OpenMP pinned to one thread before numpy loads).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402

from acapkit import acap, deform, obb, rotations  # noqa: E402
from acapkit.template import Template, box_mesh  # noqa: E402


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
    """``(cpu seconds, wall seconds)`` of one call after a warm-up on the first parts.

    CPU time of this process is the figure to read on a shared machine: other processes'
    load stretches the wall time but not it (cache contention still shows)."""
    cpu, wall = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - cpu, time.perf_counter() - wall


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


def decode_torch_before(decoder, features):
    """Baseline: the torch decode before entry-by-entry gradients (one broadcast
    ``(3, 3, 3, B, n)`` product for ``T = R S``, rows (x, part), the pinned rows
    concatenated back), chunks of ``decoder.chunk`` parts; same result."""
    import torch

    from dsgnet.acap_torch import _STRETCH

    out = []
    for lo in range(0, len(features), decoder.chunk):
        x = features[lo : lo + decoder.chunk]
        B, n = x.shape[:2]
        f = x.permute(2, 0, 1).contiguous()
        wx, wy, wz = -f[2], f[1], -f[0]
        t = torch.sqrt(wx * wx + wy * wy + wz * wz + 1e-24)
        s = torch.sin(0.5 * t)
        a, b, c = 2.0 * s * torch.cos(0.5 * t) / t, 2.0 * (s / t) ** 2, 1.0 - 2.0 * s * s
        bx, by, bz = b * wx, b * wy, b * wz
        bxy, bxz, byz = bx * wy, bx * wz, by * wz
        ax, ay, az = a * wx, a * wy, a * wz
        R = torch.stack([c + bx * wx, bxy - az, bxz + ay, bxy + az, c + by * wy, byz - ax, bxz - ay, byz + ax,
                         c + bz * wz]).reshape((3, 3) + f.shape[1:])  # fmt: skip
        T = (R[:, :, None] * f[_STRETCH].reshape((3, 3) + f.shape[1:])[None]).sum(1)
        T = T.permute(0, 2, 1, 3).reshape(3 * B, 3 * n)
        rhs = torch.from_numpy(decoder.reference.rhs_blocks.astype(np.float64) @ T.double().T.numpy())
        p = torch.cat([torch.zeros_like(rhs[:1]), torch.from_numpy(decoder.reference.solve_pinned(rhs[1:].numpy()))])
        p = (p - p.mean(dim=0, keepdim=True) + decoder.reference_mean.double().repeat_interleave(B)[None]).to(x.dtype)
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
    args = parser.parse_args()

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

    bar = v * np.array([0.3, 2.0, 0.3])
    part = deform.twist(deform.bend(deform.taper(bar, 0.6), 0.8, toward=2), 3.0)

    print("== encode one part (5402 vertices), single thread")
    t_enc = best_of(lambda: acap.encode(v, f, part))
    t_loop = best_of(lambda: encode_per_vertex(v, f, part), repeat=2)
    same = np.abs(encode_per_vertex(v, f, part)[:, 3:] - acap.encode(v, f, part)[:, 3:]).max()
    print(f"  vectorised encode  {t_enc * 1e3:7.2f} ms   (target <= 20 ms)")
    print(f"  per-vertex loop    {t_loop * 1e3:7.2f} ms   baseline, same S to {same:.1e}")
    print(f"  speed-up           {t_loop / t_enc:7.1f} x")

    print("== decode one part, after the factorisation, single thread")
    features = acap.encode(v, f, part)
    rhs = np.ascontiguousarray(ref.rhs(acap.deformation_from_features(features)[None])[1:])
    t_dec = best_of(lambda: acap.decode(features))
    t_floor = best_of(lambda: solver.solve(rhs))
    t_chol = best_of(lambda: ref.solve_pinned(rhs, backend="cholesky"))
    print(f"  decode             {t_dec * 1e3:7.2f} ms   (target <= 3 ms)")
    print(f"  one pair of triangular solves (3 right-hand sides): SuperLU {t_floor * 1e3:.2f} ms, "
          f"Cholesky {t_chol * 1e3:.2f} ms -> decode / Cholesky solve = {t_dec / t_chol:.2f}")  # fmt: skip

    print(f"== batched decode of {args.parts} parts (CPU seconds of this process, wall in brackets)")
    batch = np.repeat(features[None], args.parts, axis=0)
    batch[:, :, :3] *= np.linspace(0.2, 1.0, args.parts)[:, None, None]  # distinct parts
    batch = batch.astype(np.float32)  # as stored in shards
    t_np, w_np = timed(lambda: acap.decode(batch))
    t_old, w_old = timed(lambda: decode_superlu(ref, batch))
    same = np.abs(acap.decode(batch[:16]) - decode_superlu(ref, batch[:16])).max()
    tracemalloc.start()
    acap.decode(batch[:64])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"  numpy, Cholesky      {t_np / args.parts * 1e3:.3f} ms/part ({w_np / args.parts * 1e3:.3f})   (target <= 0.7)")
    print(f"  numpy, before        {t_old / args.parts * 1e3:.3f} ms/part ({w_old / args.parts * 1e3:.3f})   "
          f"baseline: same T, then the 340k-entry rhs operator and SuperLU 4-column solves; same result to {same:.1e}")  # fmt: skip
    print(f"  memory: peak {peak / 2**20:.0f} MiB of numpy temporaries decoding 64 parts (factors above)")
    try:
        import torch

        from dsgnet.acap_torch import ACAPDecoder

        torch.set_num_threads(1)
        decoder = ACAPDecoder()
        for dtype in (torch.float32, torch.float64):
            x = torch.tensor(batch, dtype=dtype)
            with torch.no_grad():
                t_torch, w_torch = timed(lambda: decoder(x))
                t_before, w_before = timed(lambda x=x: decode_torch_before(decoder, x))
                same = (decoder(x[:16]) - decode_torch_before(decoder, x[:16])).abs().max().item()
            name = str(dtype)[6:]
            print(f"  torch {name:7s}        {t_torch / args.parts * 1e3:.3f} ms/part "
                  f"({w_torch / args.parts * 1e3:.3f})   CPU, all {args.parts} in one call (chunks of {decoder.chunk})")
            print(f"  torch {name:7s} before {t_before / args.parts * 1e3:.3f} ms/part "
                  f"({w_before / args.parts * 1e3:.3f})   baseline: one broadcast product for T = R S; "
                  f"same result to {same:.1e}; ratio {t_before / t_torch:.2f}")  # fmt: skip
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


if __name__ == "__main__":
    main()
