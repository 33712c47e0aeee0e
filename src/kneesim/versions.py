"""Versions of kneesim, Python and the packages that shape its numbers, and the CPU that timed
them, for the provenance records every output carries (summary.json, build_report.json,
report.json, inspect.json)."""

from __future__ import annotations

import os
import platform
from importlib import metadata

VERSION_PACKAGES = ("numpy", "scipy", "sympy", "trimesh", "embreex", "numba", "matplotlib")


def cpu_description() -> str:
    """The CPU model and how many cores this process may use, e.g. ``"AMD EPYC, 2 cores"``
    (CPU timings depend on it: the same code timed on two hosts differs by more than most
    changes of it)."""
    name = ""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    name = name or platform.processor() or platform.machine() or "unknown CPU"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 0
    return f"{name}, {cores} cores"


def package_versions() -> dict:
    """Versions of kneesim, Python and :data:`VERSION_PACKAGES` (``"not installed"`` if absent),
    the numba vector setting and :func:`cpu_description`."""
    from kneesim import __version__

    from kneesim._jit_vectors import vector_setting

    out = {"kneesim": __version__, "python": platform.python_version(), "jit_vectors": vector_setting(),
           "cpu": cpu_description()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
