"""Versions of kneesim, Python and the packages that shape its numbers, for the provenance
records every output carries (summary.json, build_report.json, report.json, inspect.json)."""

from __future__ import annotations

import platform
from importlib import metadata

VERSION_PACKAGES = ("numpy", "scipy", "sympy", "trimesh", "embreex", "numba", "matplotlib")


def package_versions() -> dict:
    """Versions of kneesim, Python and :data:`VERSION_PACKAGES` (``"not installed"`` if absent)."""
    from kneesim import __version__

    from kneesim._jit_vectors import vector_setting

    out = {"kneesim": __version__, "python": platform.python_version(), "jit_vectors": vector_setting()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
