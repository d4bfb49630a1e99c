"""SynChair generation figures: the full 10,800 shapes into a temporary folder.

Run: python benchmarks/bench_synchair.py [--workers 2] [--variations 200] [--dir /tmp] [--keep]
Prints wall time, shapes/s, unique meshes, part files, bytes on disk (hard links counted
once) and where the time goes (one geometry's meshes built, formatted and written,
serially), then deletes the folder unless --keep. Target: <= 3 min on 2 cores.
BLAS and OpenMP are pinned to one thread per process before numpy loads.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from acapkit import synchair  # noqa: E402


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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variations", type=int, default=synchair.N_VARIATIONS)
    parser.add_argument("--dir", default=None, help="where to make the temporary folder")
    parser.add_argument("--keep", action="store_true", help="keep the output folder")
    args = parser.parse_args()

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
    finally:
        if args.keep:
            print(f"kept {out}")
        else:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
