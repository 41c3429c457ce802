"""Array type aliases shared by the whole package."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: A float64 NumPy array; each use states its shape and units in its docstring.
FloatArray = NDArray[np.float64]
