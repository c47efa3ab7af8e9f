"""Input checks shared by the numerical core: fail early, naming the argument."""

import numpy as np


def finite_array(name, value, dtype=np.float64):
    """Return ``value`` as a float64 array, raising ValueError if any entry is NaN or Inf."""
    array = np.asarray(value, dtype=dtype)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or Inf values")
    return array


def unit_vectors(name, value):
    """Return ``value`` (..., 3) normalised to unit length; zero-length or non-finite vectors raise."""
    vectors = finite_array(name, value)
    if vectors.shape[-1:] != (3,):
        raise ValueError(f"{name} must have a last axis of length 3, got shape {vectors.shape}")
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if np.any(length == 0.0):
        raise ValueError(f"{name} contains zero-length vectors")
    return vectors / length


def band_limit(name, lmax):
    """Return ``lmax`` as a non-negative int."""
    if isinstance(lmax, bool) or int(lmax) != lmax or lmax < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {lmax!r}")
    return int(lmax)
