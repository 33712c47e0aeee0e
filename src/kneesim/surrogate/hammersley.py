"""Hammersley quasi-random point sets in the unit hypercube, and scaling to a box.

Written by hand because scipy.stats.qmc offers Halton, Sobol and LHS but not Hammersley,
which is the design the study used.

Definition used here (n points, d dimensions, index offset ``skip``):

    point k (k = 0 .. n-1), index i = k + skip:
        u[k, 0]     = k / n                        (the Hammersley "time" coordinate)
        u[k, j]     = phi_{p_j}(i),  j = 1 .. d-1  (radical inverse in the j-th prime: 2, 3, 5, ...)

where ``phi_b(i)`` mirrors the base-b digits of i about the radix point
(``i = sum a_m b^m  ->  phi_b(i) = sum a_m b^(-m-1)``).

Choices:
- ``skip = 1`` by default. phi_b(0) = 0 in every base, so the classic set (skip = 0) starts at
  the box corner (0, ..., 0); skipping index 0 keeps coordinates 1..d-1 strictly inside the
  box. The first coordinate still starts at 0 (k / n), as in the classic definition.
- Not scrambled: the set is deterministic, so the same call gives the same design.
- Prefixes: coordinates 1..d-1 are van der Corput sequences, so every prefix is well spread in
  them, but the classic first coordinate k / n of the first m points covers only [0, m/n): the
  first 500 of 5000 classic points have a centred L2 discrepancy of 0.40 (random: 3e-3).
  ``nested=True`` fixes this for callers that use "the first m of n points" (the study's
  initial 500 of 5000): column 0 becomes ``rank(phi_q(i)) / n`` with q the d-th prime (unused
  by the other columns), i.e. the same values {0, 1/n, ..., (n-1)/n} in an order whose every
  prefix is spread. Measured (n = 5000, d = 6, centred L2): full set 8.2e-6 (classic 6.6e-6,
  unscrambled Halton 1.1e-5); first 500: 3.8e-4 (a 500-point classic set: 3.1e-4).
"""
from __future__ import annotations

import numpy as np

__all__ = ["first_primes", "radical_inverse", "hammersley", "scale_to_box"]


def first_primes(count: int) -> np.ndarray:
    """The first ``count`` primes, shape (count,), int64 (2, 3, 5, 7, ...)."""
    if count < 0:
        raise ValueError(f"first_primes: count must be >= 0, got {count}")
    primes: list[int] = []
    candidate = 2
    while len(primes) < count:
        if all(candidate % p for p in primes if p * p <= candidate):
            primes.append(candidate)
        candidate += 1
    return np.asarray(primes, dtype=np.int64)


def radical_inverse(indices: np.ndarray, base: int) -> np.ndarray:
    """Radical inverse phi_base of non-negative integers, shape like ``indices``, in [0, 1).

    Digits are accumulated from the least significant one, so for base 2 the results are
    exact dyadic rationals (e.g. 1 -> 0.5, 2 -> 0.25, 3 -> 0.75).
    """
    if base < 2:
        raise ValueError(f"radical_inverse: base must be >= 2, got {base}")
    remaining = np.asarray(indices, dtype=np.int64).copy()
    if np.any(remaining < 0):
        raise ValueError("radical_inverse: indices must be >= 0")
    result = np.zeros(remaining.shape, dtype=np.float64)
    factor = 1.0 / base
    while np.any(remaining > 0):
        result += (remaining % base) * factor
        remaining //= base
        factor /= base
    return result


def hammersley(n: int, d: int, skip: int = 1, nested: bool = False) -> np.ndarray:
    """Hammersley point set, shape (n, d), in [0, 1)^d (see the module docstring).

    Parameters
    ----------
    n : number of points (>= 1).
    d : dimension (>= 1); column 0 is k / n, column j >= 1 the radical inverse in the j-th prime.
    skip : index offset for the radical-inverse columns (default 1: drops the all-zero corner).
    nested : if True, column 0 holds the values k / n permuted so that every prefix of the set
        is well spread (see the module docstring); the full set is then a slightly less
        uniform Hammersley-like set.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"hammersley: n must be a positive integer, got {n!r}")
    if int(d) != d or d < 1:
        raise ValueError(f"hammersley: d must be a positive integer, got {d!r}")
    if int(skip) != skip or skip < 0:
        raise ValueError(f"hammersley: skip must be a non-negative integer, got {skip!r}")
    n, d, skip = int(n), int(d), int(skip)
    k = np.arange(n, dtype=np.int64)
    points = np.empty((n, d), dtype=np.float64)
    if nested:
        order_key = radical_inverse(k + skip, int(first_primes(d)[-1]))
        points[:, 0] = np.argsort(np.argsort(order_key, kind="stable"), kind="stable") / n
    else:
        points[:, 0] = k / n
    for j, base in enumerate(first_primes(d - 1), start=1):
        points[:, j] = radical_inverse(k + skip, int(base))
    return points


def scale_to_box(u: np.ndarray, lower, upper) -> np.ndarray:
    """Map points ``u`` (n, d) in [0, 1]^d affinely to the box [lower, upper] (each (d,), in the
    caller's units); returns (n, d) in those units. ``lower == upper`` gives a constant column."""
    u = np.asarray(u, dtype=np.float64)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if u.ndim != 2:
        raise ValueError(f"scale_to_box: u must have shape (n, d), got {u.shape}")
    d = u.shape[1]
    if lower.shape != (d,) or upper.shape != (d,):
        raise ValueError(
            f"scale_to_box: lower and upper must have shape ({d},), got {lower.shape} and {upper.shape}"
        )
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError(f"scale_to_box: lower/upper must be finite, got {lower} / {upper}")
    bad = np.flatnonzero(upper < lower)
    if bad.size:
        raise ValueError(
            f"scale_to_box: upper < lower in column(s) {bad.tolist()}: lower={lower[bad]}, upper={upper[bad]}"
        )
    return lower + u * (upper - lower)
