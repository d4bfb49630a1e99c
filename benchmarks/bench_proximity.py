"""Point-to-mesh distances: libigl's AABB (acapkit.geometry.proximity) beside the numpy search it
replaced (kept as the oracle), and libigl's cotangent Laplacian and edges beside ours.

Run: python benchmarks/bench_proximity.py [--results DIR | --no-results]
Single thread. Times are CPU seconds of this process (best of 3), the figure to read on a
shared machine. Queries: 10,000 surface samples (what the quality report sends) and
10,000 points in the bounding box grown by 30%.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit import registration  # noqa: E402
from acapkit.datasets import procedural
from acapkit.geometry import topology
from acapkit.geometry.proximity import MeshDistance, points_to_mesh_distance_reference  # noqa: E402
from acapkit.geometry.sampling import sample_surface  # noqa: E402
from acapkit.geometry.template import get_template  # noqa: E402


def cpu_best(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_options(parser)
    args = parser.parse_args()
    rows = []
    rng = np.random.default_rng(0)
    t = get_template()
    meshes = {
        "capsule (smooth)": procedural.capsule(),
        "torus segment": procedural.torus_segment(),
        "template box": (t.vertices, t.faces),
        "CAD seat slab": procedural.cad_slab(),
        "CAD tapered leg": procedural.cad_leg(),
        "CAD L-corner": procedural.cad_l_corner(),
    }
    print(f"{'mesh':18s} {'faces':>6s} {'query':>8s} {'numpy s':>8s} {'igl s':>8s} {'tree s':>8s} {'x':>6s} {'max diff':>9s}")
    for name, (v, f) in meshes.items():
        lo, hi = v.min(axis=0), v.max(axis=0)
        queries = {
            "surface": sample_surface(v, f, 10000, 1),
            "box": rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), size=(10000, 3)),
        }
        t_tree, tree = cpu_best(lambda: MeshDistance(v, f))
        for qname, p in queries.items():
            t_np, d_np = cpu_best(lambda: points_to_mesh_distance_reference(p, v, f))
            t_igl, d_igl = cpu_best(lambda: tree.distance(p))
            print(f"{name:18s} {len(f):6d} {qname:>8s} {t_np:8.4f} {t_igl:8.4f} {t_tree:8.4f} "
                  f"{t_np / (t_igl + t_tree):6.1f} {np.abs(d_np - d_igl).max():9.1e}")  # fmt: skip
            rows.append(figure(f"10k point distances, {name}, {qname} queries (query + tree build, CPU)",
                               t_igl + t_tree, "s", baseline=t_np, baseline_name="numpy search"))  # fmt: skip
    print("x: numpy / (igl query + tree build); max diff: largest |distance difference|")

    print("== quality report of a registration (10k samples per side, two trees)")
    for name in ("CAD seat slab", "CAD tapered leg"):
        v, f = meshes[name]
        reg = registration.register(v, f)
        t_igl, _ = cpu_best(lambda: registration.quality_report(reg.vertices, v, f, box=reg.box))
        a = sample_surface(reg.vertices, t.faces, 10000, 0)
        b = sample_surface(v, f, 10000, 1)
        t_np, _ = cpu_best(lambda: (points_to_mesh_distance_reference(a, v, f),
                                    points_to_mesh_distance_reference(b, reg.vertices, t.faces)))  # fmt: skip
        print(f"  {name:18s} report {t_igl:.3f} s in all; its two distance queries in numpy alone {t_np:.3f} s")
        rows.append(figure(f"registration quality report, {name} (CPU)", t_igl, "s", baseline=t_np,
                           baseline_name="its two queries in numpy alone"))  # fmt: skip

    print("== template cotangent Laplacian and edges")
    t_ours, _ = cpu_best(lambda: topology.laplacian(*topology.cotangent_weights(t.vertices, t.faces), len(t.vertices)))
    try:
        import igl

        t_igl, L = cpu_best(lambda: igl.cotmatrix(t.vertices, t.faces))
        ours = topology.laplacian(*topology.cotangent_weights(t.vertices, t.faces), len(t.vertices))
        diff = abs(abs(ours) - abs(L)).max()  # igl's is negative semi-definite: compare magnitudes
        t_e_ours, _ = cpu_best(lambda: topology.unique_edges(t.faces))
        t_e_igl, _ = cpu_best(lambda: igl.edges(t.faces))
        print(f"  Laplacian: ours {t_ours * 1e3:.2f} ms, igl.cotmatrix {t_igl * 1e3:.2f} ms (max |entry| difference {diff:.1e})")
        print(f"  edges: ours {t_e_ours * 1e3:.2f} ms, igl.edges {t_e_igl * 1e3:.2f} ms")
        rows += [
            figure("template cotangent Laplacian (CPU)", t_ours * 1e3, "ms", baseline=t_igl * 1e3,
                   baseline_name="igl.cotmatrix"),
            figure("template edges (CPU)", t_e_ours * 1e3, "ms", baseline=t_e_igl * 1e3, baseline_name="igl.edges"),
        ]  # fmt: skip
    except ImportError:
        print("  libigl not installed")
    path = write_result("proximity", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
