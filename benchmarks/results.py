"""Benchmark results as JSON: one file per benchmark, each figure beside the baseline it beats.

A script collects rows with :func:`figure`, then :func:`write_result` writes
``<directory>/<name>.json``: the command line, the machine (CPU, cores, memory, OS, Python
and library versions, the load average when this module was imported and when the file
is written, whether a GPU was used), the date (UTC), the git commit when the script
started (``dirty``: with uncommitted changes to tracked files), and the rows.
``benchmarks/make_table.py`` builds ``docs/benchmarks.md`` from these files.

A row's ``ratio`` is oriented so that above 1 means better than the baseline: baseline /
value where lower is better (times), value / baseline where higher is better (rates).
"""

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

#: Where results go unless ``--results`` says otherwise.
RESULTS_DIR = Path(__file__).resolve().parent / "results"

#: Libraries whose versions are recorded (read from the installed metadata, not imported).
LIBRARIES = ("numpy", "scipy", "torch", "h5py", "trimesh", "libigl")


def add_options(parser):
    """Add ``--results DIR`` and ``--no-results`` to a script's argument parser."""
    parser.add_argument("--results", default=str(RESULTS_DIR), metavar="DIR",
                        help="folder for this benchmark's JSON result (default: benchmarks/results)")  # fmt: skip
    parser.add_argument("--no-results", action="store_true", help="dry run: print the figures, write no JSON")
    return parser


def figure(name, value, unit, baseline=None, baseline_name=None, target=None, better="lower"):
    """One row of a result: a figure, the baseline it is compared with and its target.

    Parameters
    ----------
    name : str
        What the figure is, e.g. ``"encode one part"``.
    value : float or bool
        The measured figure (a bool for checks such as "same result as brute force").
    unit : str
        Unit of ``value`` and of the baseline, e.g. ``"ms"``, ``"parts/s"``, ``""``.
    baseline, baseline_name : float, str, optional
        The baseline's figure in the same unit, and what the baseline is.
    target : float or bool, optional
        The figure to reach; met when ``value <= target`` (``better="lower"``),
        ``value >= target`` (``"higher"``) or ``value == target`` (``better=None``).
    better : {"lower", "higher", None}
        Which way is better; orients ``ratio`` (above 1 beats the baseline).

    Returns
    -------
    row : dict
        ``{"name", "value", "unit", "better", "baseline": {"name", "value"} or None,
        "ratio", "target", "met"}`` (``ratio``, ``target``, ``met`` None where not given).
    """
    value = _plain(value)
    ratio = None
    if baseline is not None and better is not None and value:
        ratio = baseline / value if better == "lower" else value / baseline
    met = None
    if target is not None and value is not None:
        met = {"lower": value <= target, "higher": value >= target, None: value == target}[better]
    return {
        "name": name,
        "value": value,
        "unit": unit,
        "better": better,
        "baseline": None if baseline is None else {"name": baseline_name, "value": _plain(baseline)},
        "ratio": None if ratio is None else float(ratio),
        "target": _plain(target),
        "met": None if met is None else bool(met),
    }


def write_result(name, figures, directory=RESULTS_DIR, *, enabled=True, gpu=False, description=None):
    """Write ``<directory>/<name>.json`` (atomically) and return its path.

    Parameters
    ----------
    name : str
        The benchmark, e.g. ``"geometry"`` or ``"registration-cad"`` (one file per name).
    figures : list of dict
        Rows from :func:`figure`.
    directory : str or Path
        Folder to write into (made if missing).
    enabled : bool
        False for a dry run (``--no-results``): nothing is written, None is returned.
    gpu : bool
        Whether the benchmark ran on a GPU.
    description : str, optional
        What the benchmark measures, a sentence or two (see :func:`description_of`).

    Returns
    -------
    path : Path or None
    """
    if not enabled:
        return None
    result = {
        "name": name,
        "description": description,
        "command": shlex.join(["python", *sys.argv]),
        "argv": list(sys.argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": _COMMIT_AT_START,
        "machine": machine(gpu),
        "figures": figures,
    }
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(path)
    return path


def description_of(docstring):
    """The first paragraph of a script's docstring, on one line: what it measures."""
    return " ".join(docstring.strip().split("\n\n")[0].split())


def machine(gpu=False):
    """The machine a result was measured on, as a JSON-ready dict."""
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory_gib": _memory_gib(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "libraries": {lib: _version(lib) for lib in LIBRARIES},
        "load_average_start": list(_LOAD_AT_START),
        "load_average_end": list(os.getloadavg()),
        "gpu": bool(gpu),
    }


def git_commit():
    """``{"sha", "dirty"}`` of the checkout holding this file, or None outside git."""
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, check=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return {"sha": sha.stdout.strip(), "dirty": bool(status.stdout.strip())}


# the scripts import this module first thing: the load and the checkout when the benchmark started
_LOAD_AT_START = os.getloadavg()
_COMMIT_AT_START = git_commit()


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _memory_gib():
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _version(library):
    try:
        return metadata.version(library)
    except metadata.PackageNotFoundError:
        return None


def _plain(x):
    """numpy scalars as Python numbers, so ``json`` writes them."""
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return x.item() if hasattr(x, "item") else float(x)
