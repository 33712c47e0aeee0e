"""kneesim: fast dynamic simulation of total knee replacement contact.

Data flow: geometry -> contact model (EF or Kriging surrogate) -> Stanmore simulator -> study.
Frames, units and sign conventions: docs/conventions.md (implemented in
:mod:`kneesim.geometry.pose`).
"""

from pathlib import Path as _Path

from kneesim._numba_cache import invalidate_stale_caches as _invalidate_stale_caches

__version__ = "0.1.0"

# Before any module compiles: numba's caches do not notice edits to the modules a cached function
# calls into (see kneesim._numba_cache).
_invalidate_stale_caches(_Path(__file__).resolve().parent)
