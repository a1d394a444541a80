"""Typed array aliases shared across the package (as in av2-api ``utils/typing.py``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

NDArrayFloat = npt.NDArray[np.floating[Any]]
NDArrayFloat32 = npt.NDArray[np.float32]
NDArrayFloat64 = npt.NDArray[np.float64]
NDArrayInt = npt.NDArray[np.int64]
NDArrayBool = npt.NDArray[np.bool_]
