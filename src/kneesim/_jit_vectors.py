"""Let numba's LLVM use 512-bit vectors on AVX-512 machines (kneesim's compiled code).

Why: LLVM's default for Intel's AVX-512 CPUs (Skylake-X, Ice Lake, Sapphire Rapids) is
"prefer-256-bit" (it avoids the clock drop that 512-bit instructions caused on the first
AVX-512 chips), so the loop vectoriser emits 4-double ymm code even where the CPU has 8-double
zmm registers (on AMD Zen 5, ``znver5``, LLVM's own tuning already emits zmm code: there the
setting changes nothing). The surrogate's cost is one such loop (the Kriging kernel pass over the training
points: distance, exp, weighted sums); with 512-bit vectors it runs ~1.3-1.5x faster here
(docs/performance.md), while the EF model's cost (ray casting in Embree, numpy) does not move.
numba's only handle on this is its process-wide target-feature string ``NUMBA_CPU_FEATURES``
(numba's own vectorisation tests set ``-prefer-256-bit`` the same way), read when its first
compiled function is declared; so this runs from ``kneesim/__init__.py`` before any kneesim
module declares one.

What it does, once per process: on a CPU that reports ``avx512f``, sets ``NUMBA_CPU_FEATURES``
(and numba's config, if numba is already imported) to the host's own feature string (exactly
what numba would use) plus ``-prefer-256-bit``. Nothing else changes: the instruction set is
the host's. It leaves everything alone where the user already chose (``NUMBA_CPU_FEATURES`` or
``NUMBA_CPU_NAME`` set), where ``KNEESIM_VECTOR_BITS=256`` opts out, where numba has already
built its code generator (another library compiled first: the setting could no longer take
effect), and on CPUs without AVX-512. Child processes (local workers) inherit the environment,
so they compile the same code. numba's caches are keyed by the feature string, so a cache made
under one setting is never loaded under another.
"""
from __future__ import annotations

import os
import sys

OPT_OUT_VARIABLE = "KNEESIM_VECTOR_BITS"
_NO_PREFERENCE = "-prefer-256-bit"


def _cpu_reports_avx512() -> bool:
    """True if the CPU reports AVX-512F (Linux /proc/cpuinfo; elsewhere LLVM's host query)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f" in line
        return False
    except OSError:
        pass
    try:
        import llvmlite.binding as llvm

        return bool(llvm.get_host_cpu_features().get("avx512f", False))
    except Exception:  # noqa: BLE001 - any failure: keep numba's default
        return False


def _codegen_built() -> bool:
    """True if numba (already imported) has created its CPU code generator."""
    registry = sys.modules.get("numba.core.registry")
    target = getattr(registry, "cpu_target", None) if registry is not None else None
    return target is not None and "_toplevel_target_context" in vars(target)


def configure(environ=os.environ) -> str:
    """Apply the setting described in the module docstring (once per process; ``environ`` is
    the environment to read and write). Returns what holds: ``"512"`` (set here, or already in
    the user's NUMBA_CPU_FEATURES), ``"user"`` (another NUMBA_CPU_FEATURES / NUMBA_CPU_NAME), ``"256"`` (opted out, no AVX-512, or numba
    already compiling with its default)."""
    if environ.get("NUMBA_CPU_FEATURES") or environ.get("NUMBA_CPU_NAME"):
        return "512" if _NO_PREFERENCE in environ.get("NUMBA_CPU_FEATURES", "") else "user"
    if environ.get(OPT_OUT_VARIABLE, "").strip() == "256" or not _cpu_reports_avx512():
        return "256"
    if _codegen_built():
        return "256"
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    except Exception:  # noqa: BLE001 - any failure: keep numba's default
        return "256"
    value = f"{features},{_NO_PREFERENCE}" if features else _NO_PREFERENCE
    environ["NUMBA_CPU_FEATURES"] = value
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba imported, its code generator not built yet
        config.CPU_FEATURES = value
    return "512"


def vector_setting(environ=os.environ) -> str:
    """The vector setting numba compiles with in this process, for the records of a run."""
    features = environ.get("NUMBA_CPU_FEATURES", "")
    if _NO_PREFERENCE in features:
        return "512-bit vectors (NUMBA_CPU_FEATURES has -prefer-256-bit)"
    if features or environ.get("NUMBA_CPU_NAME"):
        return "user's NUMBA_CPU_FEATURES / NUMBA_CPU_NAME"
    if not _cpu_reports_avx512():
        return "numba default (the CPU has no AVX-512)"
    return "numba default (LLVM's own vector width for this AVX-512 CPU: 256-bit on Intel's)"
