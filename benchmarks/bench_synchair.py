"""SynChair figures: generating the full 10,800 shapes, or preprocessing a subset of them.

Run: python benchmarks/bench_synchair.py [--workers 2] [--variations 200] [--dir /tmp] [--keep]
     [--results DIR | --no-results]   (writes benchmarks/results/synchair.json)
Prints wall time, shapes/s, unique meshes, part files, bytes on disk (hard links counted
once) and where the time goes (one geometry's meshes built, formatted and written,
serially), then deletes the folder unless --keep. Target: <= 3 min on 2 cores.

Run: python benchmarks/bench_synchair.py --preprocess [--structures 0-5] [--variations 4]
     [--remesh] [--workers 2]   (writes synchair-preprocess.json, or synchair-preprocess-remesh.json)
Generates the subset, runs `acapkit preprocess` on it and prints shapes/min, the seconds
of every stage summed over the workers with their shares (the goal: registration >= 90%
where parts need registering, i.e. with --remesh) and the time projected from the
subset's per-shape cost for 10,800 such shapes (the full SynChair: its parts have the
template's topology; with --remesh, every part registered, as PartNet's) on this machine
and on a 64-core cluster.
The workers fork from a process that has already loaded the libraries and the template,
so one-time start-up costs stay out of the stage times.

BLAS and OpenMP are pinned to one thread per process before numpy loads.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit.datasets import synchair  # noqa: E402


def disk_usage(folder):
    """Bytes of the files under ``folder``, each inode once, and the number of files."""
    seen, total, files = set(), 0, 0
    for root, _, names in os.walk(folder):
        for name in names:
            st = os.stat(os.path.join(root, name))
            files += 1
            if st.st_ino not in seen:
                seen.add(st.st_ino)
                total += st.st_size
    return total, files


def per_geometry_costs(geometry_id=0):
    """Seconds to build, format and write every pool mesh of one geometry, serially."""
    tessellation = synchair.template_tessellation()
    geometry = synchair.ChairGeometry(synchair.geometry_parameters(geometry_id))
    t = time.perf_counter()
    meshes = [geometry.vertices(role, tessellation) for role in geometry.roles]
    build = time.perf_counter() - t
    t = time.perf_counter()
    data = [tessellation.obj_bytes(v) for v in meshes]
    fmt = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        for k, d in enumerate(data):
            with open(os.path.join(tmp, f"{k}.obj"), "wb") as fh:
                fh.write(d)
        write = time.perf_counter() - t
    return len(meshes), build, fmt, write


#: The full SynChair: 54 structures x 200 geometries.
FULL_SHAPES = 54 * synchair.N_VARIATIONS


def bench_preprocess(args, out):
    """Generate the subset into ``out``, preprocess it, print the figures."""
    from pipelines.preprocess import preprocess
    from pipelines.stages import STAGES, Params

    _warm_up()
    data, shards = os.path.join(out, "synchair"), os.path.join(out, "shards")
    structures = synchair.parse_structures(args.structures) if args.structures else None
    synchair.generate(data, structures=structures, variations=args.variations, remesh=args.remesh,
                      workers=args.workers)  # fmt: skip
    t = time.perf_counter()
    summary = preprocess(data, shards, Params(), workers=args.workers)
    wall = time.perf_counter() - t
    n, parts = summary["shapes_written"], summary["parts_written"]
    stages = {**summary["stage_seconds"], "write shards": summary["write_seconds"]}
    total = sum(stages.values())
    kind = "remeshed: every part registered" if args.remesh else "template topology: no registration"
    print(f"preprocess: {n} shapes, {parts} parts ({kind}), {args.workers} workers")
    print(f"  wall time        {wall:8.1f} s      {60 * n / wall:.2f} shapes/min")
    print(f"  stage seconds, summed over workers ({total:.1f} s, {total / n:.2f} s per shape):")
    for name in (*STAGES, "write shards"):
        print(f"    {name:<14} {stages[name]:8.1f} s  {100 * stages[name] / total:5.1f}%")
    # the per-shape stages scale with the cores (at this machine's per-core rate); the
    # shard writing, at the end in the main process, does not
    parallel = (wall - summary["write_seconds"]) * args.workers / n
    serial = summary["write_seconds"] / n
    print(f"  projected for {FULL_SHAPES} shapes like these (the full SynChair) from {parallel:.2f} core-s per shape "
          f"and {1e3 * serial:.0f} ms of shard writing per shape: "
          f"{_hours(FULL_SHAPES * (parallel / args.workers + serial))} on {args.workers} cores, "
          f"{_hours(FULL_SHAPES * (parallel / 64 + serial))} on 64 cores")  # fmt: skip
    register = stages.get("register", 0.0)
    rows = [
        figure(f"preprocess, {args.workers} workers", 60 * n / wall, "shapes/min", better="higher"),
        figure("registration share of stage seconds", 100 * register / total, "%",
               target=90.0 if args.remesh else None, better="higher"),
        figure(f"projected for the full SynChair ({FULL_SHAPES} shapes), {args.workers} cores",
               FULL_SHAPES * (parallel / args.workers + serial) / 3600, "h"),
        figure(f"projected for the full SynChair ({FULL_SHAPES} shapes), 64 cores",
               FULL_SHAPES * (parallel / 64 + serial) / 3600, "h"),
    ]  # fmt: skip
    name = "synchair-preprocess-remesh" if args.remesh else "synchair-preprocess"
    path = write_result(name, rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


def _warm_up():
    """Load what every worker needs once, so forked workers start warm."""
    import scipy.spatial  # noqa: F401
    import trimesh  # noqa: F401

    from acapkit import registration  # noqa: F401
    from acapkit.geometry import acap
    from acapkit.geometry.template import get_template

    template = get_template()
    acap.encode(template.vertices, template, encoding="reference")


def _hours(seconds):
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variations", type=int, default=None, help="default: 200, or 4 with --preprocess")
    parser.add_argument("--dir", default=None, help="where to make the temporary folder")
    parser.add_argument("--keep", action="store_true", help="keep the output folder")
    parser.add_argument("--preprocess", action="store_true", help="preprocess a subset instead")
    parser.add_argument("--structures", default=None, help="with --preprocess: e.g. 0-5 (default: all 54)")
    parser.add_argument("--remesh", action="store_true", help="with --preprocess: parts that need registering")
    add_options(parser)
    args = parser.parse_args()
    if args.variations is None:
        args.variations = 4 if args.preprocess else synchair.N_VARIATIONS

    if args.preprocess:
        out = tempfile.mkdtemp(prefix="preprocess-bench-", dir=args.dir)
        try:
            bench_preprocess(args, out)
        finally:
            if args.keep:
                print(f"kept {out}")
            else:
                shutil.rmtree(out, ignore_errors=True)
        return

    synchair.template_tessellation()  # the template (built once per process) is not the run
    out = tempfile.mkdtemp(prefix="synchair-bench-", dir=args.dir)
    try:
        t = time.perf_counter()
        summary = synchair.generate(out, variations=args.variations, workers=args.workers)
        wall = time.perf_counter() - t
        size, files = disk_usage(out)
        n, build, fmt, write = per_geometry_costs()
        print(f"SynChair: {summary['shapes']} shapes, {args.workers} workers")
        print(f"  wall time        {wall:8.1f} s      target <= 180 s")
        print(f"  shapes/s         {summary['shapes'] / wall:8.1f}")
        print(f"  unique meshes    {summary['meshes']:8d}        part files {summary['objs']} (hard links)")
        print(f"  bytes on disk    {size / 1e9:8.2f} GB     {files} files, hard links counted once")
        print(f"  train / test     {summary['train']} / {summary['test']}")
        print(f"one geometry, serial ({n} meshes): build {build * 1e3:.0f} ms, OBJ text {fmt * 1e3:.0f} ms, "
              f"write {write * 1e3:.0f} ms")  # fmt: skip
        shapes = summary["shapes"]
        # the 180 s target is for the full 10,800 shapes; a subset is held to its share of it
        rows = [
            figure(f"generate {shapes} shapes, {args.workers} workers", wall, "s",
                   target=180.0 * shapes / FULL_SHAPES),
            figure("generate", shapes / wall, "shapes/s", better="higher"),
            figure("bytes on disk per shape (hard links once)", size / shapes / 1e3, "kB"),
        ]  # fmt: skip
        path = write_result("synchair", rows, args.results, enabled=not args.no_results,
                            description=description_of(__doc__))  # fmt: skip
        if path:
            print(f"results: {path}")
    finally:
        if args.keep:
            print(f"kept {out}")
        else:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
