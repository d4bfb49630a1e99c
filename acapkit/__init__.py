"""acapkit: the geometry core of the toolkit (no torch).

Template box mesh, oriented boxes, ACAP encode/decode, mesh I/O and rendering, as
small functions over numpy arrays. See ``docs/`` for the conventions.
"""

__version__ = "0.1.0"
