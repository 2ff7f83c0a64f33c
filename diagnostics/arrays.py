"""Inputs of the diagnostics as NumPy arrays: one conversion with one error message."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["as_numpy"]


def as_numpy(a, name: str, dtype=np.float64) -> np.ndarray:
    """``a`` (tensor, array or nested sequence) as a NumPy array.

    Args:
        a: the input.
        name: its name in the error message.
        dtype: the array's dtype; ``None`` keeps the input's numeric (or boolean) dtype.

    Raises:
        TypeError: ``a`` is not numeric.
    """
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    try:
        out = np.asarray(a) if dtype is None else np.asarray(a, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a numeric array or tensor, got "
                        f"{type(a).__name__}") from err
    if out.dtype == object or not (np.issubdtype(out.dtype, np.number) or out.dtype == bool):
        raise TypeError(f"{name} must be a numeric array or tensor, got dtype {out.dtype}")
    return out
