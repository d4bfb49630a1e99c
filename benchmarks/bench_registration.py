"""Registration figures on procedural parts, beside trimesh's nricp_amberg, then on
CAD-like low-poly parts and flat parts.

Run: python benchmarks/bench_registration.py [--skip-baseline] [--only smooth|cad|flat|crease] [--compare REV]
     [--results DIR | --no-results]   (writes benchmarks/results/registration[-ONLY].json)
Both methods start from the template placed in the part's OBB and are scored by the
same quality report (symmetric Chamfer mean distance and Hausdorff on 10k samples per
side, over the bounding-box diagonal; inverted triangles). Single thread. For the CAD
and flat parts: CPU seconds of this process (the figure to read on a shared machine),
folds, min det, Chamfer, Hausdorff and the ACAP round trip (decode of the encoded
registration against it, mean and max over the diagonal). ``--compare REV`` registers
each CAD and flat part also with ``acapkit/registration.py`` as of git revision REV (loaded
beside this one), the two alternately, so both rows come from the same run and load.
``--only crease``: the ACAP round trip of one template face folded 90 degrees along a line
(no registration): what a sharp crease costs the representation at the template's spacing.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit import registration  # noqa: E402
from acapkit.datasets import procedural
from acapkit.geometry import boxes as obb
from acapkit.geometry.template import get_template  # noqa: E402


def amberg(vertices, faces):
    """trimesh's optimal-step NICP from the same OBB start; returns (vertices, seconds)."""
    t = get_template()
    box = obb.fit_obb(vertices)
    source = trimesh.Trimesh(box.place_template(t.vertices), t.faces, process=False)
    target = trimesh.Trimesh(vertices, faces, process=False)
    start = time.perf_counter()
    result = trimesh.registration.nricp_amberg(source, target)
    return np.asarray(result), time.perf_counter() - start, box


def flat_parts():
    """Zero-thickness parts: the template squashed flat, a two-triangle rectangle, a disc, a ring."""
    t = get_template()
    a = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    disc_v = np.vstack([[0.0, 0.0, 0.0], np.column_stack([0.2 * np.cos(a), 0.2 * np.sin(a), 0.0 * a])])
    disc_f = np.array([[0, i + 1, (i + 1) % 64 + 1] for i in range(64)])
    return {
        "squashed template": lambda: (t.vertices * [1.0, 1.0, 0.0], t.faces),
        "flat rectangle": lambda: (np.array([[0, 0, 0], [0.5, 0, 0], [0.5, 0.3, 0], [0, 0.3, 0.0]]),
                                   np.array([[0, 1, 2], [0, 2, 3]])),  # fmt: skip
        "flat disc": lambda: (disc_v, disc_f),
        "flat ring": procedural.flat_ring,
    }


def registration_at(revision):
    """``acapkit/registration.py`` as of a git revision, as a module beside the current one."""
    root = Path(__file__).resolve().parents[1]
    source = subprocess.run(["git", "show", f"{revision}:acapkit/registration.py"], cwd=root, check=True,
                            capture_output=True, text=True).stdout  # fmt: skip
    module = sys.modules.setdefault(f"registration_{revision}", types.ModuleType(f"registration_{revision}"))
    exec(compile(source, f"{revision}:acapkit/registration.py", "exec"), module.__dict__)
    return module


def cad_table(parts, versions, rows):
    """One row per part and version (``{label: registration module}``), versions alternating;
    the current version's figures are appended to ``rows``."""
    print(f"{'part':18s} {'version':>8s} {'faces':>5s} {'cpu s':>6s} {'start':>7s} {'inv':>4s} {'min det':>8s} "
          f"{'chamfer':>9s} {'hausdorff':>9s} {'rt mean':>8s} {'rt max':>8s}")  # fmt: skip
    for name, build in parts.items():
        v, f = build()
        for label, module in versions.items():
            cpu = time.process_time()
            r = module.register(v, f).report
            cpu = time.process_time() - cpu
            print(f"{name:18s} {label:>8s} {len(f):5d} {cpu:6.2f} {r['start']:>7s} {r['inverted_triangles']:4d} "
                  f"{r['min_det']:8.1e} {r['chamfer_mean']:9.2e} {r['hausdorff']:9.2e} "
                  f"{r['acap_roundtrip_mean']:8.1e} {r['acap_roundtrip_max']:8.1e}", flush=True)  # fmt: skip
            if label == "now":
                rows += [figure(f"{name}: CPU", cpu, "s"), figure(f"{name}: Chamfer", r["chamfer_mean"], "of diagonal"),
                         figure(f"{name}: inverted triangles", r["inverted_triangles"], "", target=0)]  # fmt: skip


def crease_table(figures):
    """The ACAP round trip of the template's x = -0.25 face alone (a 31 x 31 grid sheet,
    spacing h = 1/60) folded 90 degrees about a line across it: sharp on a vertex row,
    halfway between two rows (one edge cuts the corner off), rounded with radius r, or
    sharp on a row with the rows graded towards it (spacing ``h (1 - (1 - g) exp(-(k /
    2.5)^2))`` k rows away, scaled to keep the sheet's length)."""
    from acapkit.geometry import acap

    t = get_template()
    on = np.abs(t.vertices[:, 0] + 0.25) < 1e-9
    index = np.full(len(on), -1)
    index[on] = np.arange(on.sum())
    faces = index[t.faces[on[t.faces].all(axis=1)]]
    y, z = t.vertices[on, 1], t.vertices[on, 2]
    sheet = acap.ACAPReference(np.column_stack([y, z, 0.0 * y]), faces)
    h = 0.5 / 30
    rows = np.round(y / h).astype(int) + 15

    def folded(s, radius=0.0):
        """The sheet with its points at arc length ``s`` from the fold's middle."""
        arc = 0.5 * np.pi * radius
        a, b = s < -arc / 2, s > arc / 2
        p = np.column_stack([-s - arc / 2 + radius, 0.0 * s, z])  # on the first leg
        p[b, 0], p[b, 1] = 0.0, s[b] - arc / 2 + radius
        m = ~a & ~b
        angle = (s[m] + arc / 2) / max(radius, 1e-300)  # 0 to pi/2 on the round
        p[m, 0], p[m, 1] = radius - radius * np.sin(angle), radius - radius * np.cos(angle)
        return p

    def graded(g):
        k = np.arange(30) - 14.5  # edge midpoints, rows from the crease
        d = 1.0 - (1.0 - g) * np.exp(-((k / 2.5) ** 2))
        d *= 30.0 / d.sum()
        at = np.concatenate([[0.0], np.cumsum(d)]) * h
        return at[rows] - at[15], d[14]

    cases = [("sharp, on a row", folded(y), 1.0), ("sharp, between rows", folded(y - h / 2), 1.0)]
    cases += [(f"rounded, r = {r:g} h", folded(y, r * h), 1.0) for r in (1, 2, 3)]
    for g in (0.5, 0.3, 0.2):
        s, crease = graded(g)
        cases.append((f"sharp, rows graded g={g}", folded(s), crease))
    print(f"{'fold':28s} {'crease spacing':>14s} {'rt mean':>8s} {'rt max':>8s}")
    for name, p, crease in cases:
        features = acap.encode(p, (sheet.vertices, faces), encoding="reference")
        decoded = acap.decode(features, reference=sheet, center=p.mean(axis=0))
        e = np.linalg.norm(decoded - p, axis=1) / np.linalg.norm(np.ptp(p, axis=0))
        print(f"{name:28s} {crease:12.2f} h {e.mean():8.1e} {e.max():8.1e}")
        figures.append(figure(f"crease round trip max, {name}", e.max(), "of diagonal"))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-baseline", action="store_true", help="only our registration")
    parser.add_argument("--only", choices=("smooth", "cad", "flat", "crease"), help="one part set")
    parser.add_argument("--compare", metavar="REV", help="CAD and flat parts also with registration.py at REV")
    add_options(parser)
    args = parser.parse_args()
    rows = []
    result_name = "registration" + (f"-{args.only}" if args.only else "")
    if args.only == "crease":
        print("== a 90-degree crease on one template face (ACAP round trip only, over the sheet's diagonal)")
        crease_table(rows)
        path = write_result(result_name, rows, args.results, enabled=not args.no_results,
                            description=description_of(__doc__))  # fmt: skip
        if path:
            print(f"results: {path}")
        return
    versions = {"now": registration}
    if args.compare:
        versions = {args.compare[:8]: registration_at(args.compare), "now": registration}
    for module in versions.values():
        module.register(*procedural.cylinder())  # build the template caches once
    if args.only in (None, "cad"):
        print("== CAD-like low-poly parts (acapkit.datasets.procedural.CAD_PARTS, the L-bracket, a T soup)")
        cad_table({**procedural.CAD_PARTS, "L-bracket": procedural.l_bracket, "T soup": procedural.t_soup}, versions,
                  rows)  # fmt: skip
    if args.only in (None, "flat"):
        print("== flat parts (zero thickness)")
        cad_table(flat_parts(), versions, rows)
    if args.only not in (None, "smooth"):
        path = write_result(result_name, rows, args.results, enabled=not args.no_results,
                            description=description_of(__doc__))  # fmt: skip
        if path:
            print(f"results: {path}")
        return
    print("== procedural parts")
    if not args.skip_baseline:
        try:
            import rtree  # noqa: F401  (trimesh's closest points, inside nricp_amberg)
        except ImportError:
            print("  (baseline skipped: trimesh's nricp_amberg needs rtree: pip install rtree)")
            args.skip_baseline = True
    header = (f"{'part':14s} {'ours s':>7s} {'cpu s':>6s} {'chamfer':>9s} {'hausdorff':>9s} {'inv':>4s} "
              f"{'min det':>8s} {'rt mean':>8s} {'rt max':>8s}")  # fmt: skip
    if not args.skip_baseline:
        header += f" | {'amberg s':>8s} {'chamfer':>9s} {'inv':>5s} | {'time x':>6s} {'error x':>7s}"
    print(header)
    for name, build in procedural.PARTS.items():
        v, f = build()
        cpu = time.process_time()
        ours = registration.register(v, f)
        cpu = time.process_time() - cpu
        r = ours.report
        line = (f"{name:14s} {r['seconds']:7.2f} {cpu:6.2f} {r['chamfer_mean']:9.2e} {r['hausdorff']:9.2e} "
                f"{r['inverted_triangles']:4d} {r['min_det']:8.3f} {r['acap_roundtrip_mean']:8.1e} "
                f"{r['acap_roundtrip_max']:8.1e}")  # fmt: skip
        if not args.skip_baseline:
            base_v, seconds, box = amberg(v, f)
            b = registration.quality_report(base_v, v, f, box=box)
            ratio = b["chamfer_mean"] / r["chamfer_mean"] if r["chamfer_mean"] > 1e-9 else float("nan")
            line += (f" | {seconds:8.2f} {b['chamfer_mean']:9.2e} {b['inverted_triangles']:5d} | "
                     f"{seconds / r['seconds']:6.1f} {ratio:7.1f}")  # fmt: skip
        rows.append(figure(f"{name}: seconds", r["seconds"], "s", baseline=None if args.skip_baseline else seconds,
                           baseline_name="trimesh nricp_amberg"))  # fmt: skip
        rows.append(figure(f"{name}: Chamfer", r["chamfer_mean"], "of diagonal",
                           baseline=None if args.skip_baseline else b["chamfer_mean"],
                           baseline_name="trimesh nricp_amberg"))  # fmt: skip
        print(line, flush=True)
    print("time x: baseline seconds / ours; error x: baseline chamfer / ours (higher is better for us;")
    print("nan where ours is exact: the thin panel is a box, which the OBB start already fits)")
    print(f"smooth genus-0 parts (the accuracy target): {', '.join(procedural.SMOOTH)}")

    big = trimesh.creation.icosphere(subdivisions=8)
    v = np.asarray(big.vertices) * [0.1, 0.5, 0.2]
    t = time.perf_counter()
    r = registration.register(v, np.asarray(big.faces)).report
    print(f"1.3M-triangle ellipsoid: {time.perf_counter() - t:.1f} s in all (registration {r['seconds']:.1f} s), "
          f"chamfer {r['chamfer_mean']:.2e}, inverted {r['inverted_triangles']}")  # fmt: skip
    rows.append(figure("1.3M-triangle ellipsoid: registration", r["seconds"], "s"))
    path = write_result(result_name, rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
