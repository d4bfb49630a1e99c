"""dsgnet: DSG-Net in torch (model, training, applications), reading acapkit's shards.

From Python (docs/api.md)::

    import dsgnet
    run = dsgnet.load_run("demo/run")
    shape = dsgnet.mix(run, structure="s00_g0000", geometry="s21_g0001")
    dsgnet.save(shape, "mixed/")

The names below load lazily, so ``import dsgnet`` (and ``dsgnet --help``) does not pay for
torch until a function is used.
"""

import importlib

from acapkit.version import __version__

#: public name -> (the module that defines it, its name there)
_EXPORTS = {
    "LoadedRun": ("dsgnet.runs", "LoadedRun"),
    "ShapeGeometry": ("dsgnet.apps", "ShapeGeometry"),
    "TrainOptions": ("dsgnet.train.trainer", "Options"),
    "TrainRun": ("dsgnet.train.trainer", "Run"),
    "decode": ("dsgnet.api", "decode"),
    "generate": ("dsgnet.api", "generate"),
    "interpolate": ("dsgnet.api", "interpolate"),
    "load_run": ("dsgnet.runs", "load_run"),
    "mix": ("dsgnet.api", "mix"),
    "reconstruct": ("dsgnet.api", "reconstruct"),
    "save": ("dsgnet.api", "save"),
    "stored": ("dsgnet.api", "stored"),
}

__all__ = ["LoadedRun", "ShapeGeometry", "TrainOptions", "TrainRun", "__version__", "decode", "generate",
           "interpolate", "load_run", "mix", "reconstruct", "save", "stored"]  # fmt: skip


def __getattr__(name):
    if name in _EXPORTS:
        module, attribute = _EXPORTS[name]
        return getattr(importlib.import_module(module), attribute)
    raise AttributeError(f"module 'dsgnet' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
