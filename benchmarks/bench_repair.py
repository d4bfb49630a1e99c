"""What `--repair` (pymeshlab cleaning + isotropic remeshing) does to registration on soups.

Run: python benchmarks/bench_repair.py [--parts cylinder,bent_plank,...] [--seeds 3] [--results DIR | --no-results]
Each procedural part is turned into a PartNet-like soup: every triangle keeps its own
three corners, each corner moved by up to 1e-7 of the diagonal (so exact welding finds
nothing to merge), a third of the triangles wound the other way, and one triangle in ten
duplicated. It is registered as is and after :func:`acapkit.geometry.repair.repair`, with
several sampling seeds (registration's result varies with its surface samples). Both
results are scored against the *original soup* by the same quality report (symmetric
Chamfer mean and Hausdorff over the diagonal, on 10k samples per side; inverted
triangles = fold-overs); time includes the repair. Single thread. Needs the [remesh]
extra.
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
from acapkit.geometry.repair import repair  # noqa: E402

PARTS = ("cylinder", "capsule", "bent_plank", "l_bracket", "torus_segment", "bevelled_bar", "thin_panel")


def soup(vertices, faces, seed=0):
    """A PartNet-like triangle soup of a clean mesh (see the module docstring)."""
    rng = np.random.default_rng(seed)
    diagonal = np.linalg.norm(np.ptp(vertices, axis=0))
    corners = vertices[faces].reshape(-1, 3) + rng.uniform(-1e-7, 1e-7, (3 * len(faces), 3)) * diagonal
    tris = np.arange(len(corners)).reshape(-1, 3)
    flip = rng.random(len(tris)) < 1 / 3
    tris[flip] = tris[flip][:, ::-1]
    dup = tris[rng.random(len(tris)) < 0.1]
    return corners, np.concatenate([tris, dup])


def run(vertices, faces, target, fix, seed=0, edge=1.0):
    start = time.perf_counter()
    v, f = repair(vertices, faces, target_edge_percent=edge) if fix else (vertices, faces)
    repaired = time.perf_counter() - start
    result = registration.register(v, f, registration.RegistrationOptions(seed=seed))
    seconds = time.perf_counter() - start
    report = registration.quality_report(result.vertices, *target)
    return seconds, repaired, len(v), report


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default=",".join(PARTS))
    parser.add_argument("--seeds", type=int, default=3, help="registration sampling seeds per part and mode")
    parser.add_argument("--edge", type=float, default=2.0, help="remeshing target edge, percent of the diagonal")
    add_options(parser)
    args = parser.parse_args()
    registration.register(*procedural.cylinder())  # build the template caches once
    print("per part and mode: median over seeds of seconds and Chamfer/Hausdorff (of the diagonal); folds = "
          "inverted triangles, summed over seeds")
    print(f"{'part':14s} {'input':>6s} {'mode':7s} {'verts':>6s} {'s':>6s} {'repair s':>8s} {'chamfer':>9s} "
          f"{'hausdorff':>9s} {'folds':>5s}")  # fmt: skip
    rows = []
    for name in args.parts.split(","):
        clean = getattr(procedural, name)()
        s = soup(*clean)
        for fix in (False, True):
            runs = [run(*s, target=s, fix=fix, seed=seed, edge=args.edge) for seed in range(args.seeds)]
            for seconds, _, _, r in runs:
                rows.append((name, fix, seconds, r))
            n, repaired = runs[0][2], np.median([x[1] for x in runs])
            seconds = np.median([x[0] for x in runs])
            ch = np.median([x[3]["chamfer_mean"] for x in runs])
            hd = np.median([x[3]["hausdorff"] for x in runs])
            folds = sum(x[3]["inverted_triangles"] for x in runs)
            print(f"{name:14s} {len(s[0]):6d} {'repair' if fix else 'as is':7s} {n:6d} {seconds:6.2f} {repaired:8.2f} "
                  f"{ch:9.2e} {hd:9.2e} {folds:5d}", flush=True)
    means = {}
    for fix in (False, True):
        sel = [r for r in rows if r[1] == fix]
        means[fix] = (np.mean([r[2] for r in sel]), np.median([r[3]["chamfer_mean"] for r in sel]),
                      sum(r[3]["inverted_triangles"] for r in sel))  # fmt: skip
        print(f"{'repair' if fix else 'as is'}: mean {means[fix][0]:.2f} s/part, Chamfer median "
              f"{means[fix][1]:.2e}, folds total {means[fix][2]}")  # fmt: skip
    rows = [
        figure("register after repair, mean", means[True][0], "s/part", baseline=means[False][0],
               baseline_name="soup as is"),
        figure("register after repair, Chamfer median", means[True][1], "of diagonal", baseline=means[False][1],
               baseline_name="soup as is"),
        figure("register after repair, folds total", means[True][2], "triangles", baseline=means[False][2],
               baseline_name="soup as is"),
    ]  # fmt: skip
    path = write_result("repair", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
