"""Type aliases shared by the public API (shapes are in each docstring)."""

import os
from typing import Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: a path a function reads or writes
PathLike = Union[str, "os.PathLike[str]"]
#: float64 arrays: vertices (n, 3), features (n, 9), points (n, 3)
FloatArray = NDArray[np.float64]
#: integer arrays: faces (m, 3)
IntArray = NDArray[np.int64]
#: one mesh as arrays
Mesh = tuple[FloatArray, IntArray]

__all__ = ["ArrayLike", "FloatArray", "IntArray", "Mesh", "PathLike"]
