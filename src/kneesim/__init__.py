"""kneesim: fast dynamic simulation of total knee replacement contact.

Data flow: geometry -> contact model (EF or Kriging surrogate) -> Stanmore simulator -> study.
Frames, units and sign conventions: docs/conventions.md (implemented in
:mod:`kneesim.geometry.pose`).

The public API is importable from here (``from kneesim import ContactSpec, build_contact_model,
simulate, load_surrogate``); each name is imported from its module on first use, so ``import
kneesim`` itself loads none of numpy, scipy or numba.
"""

from pathlib import Path as _Path

from kneesim import _jit_vectors
from kneesim._numba_cache import invalidate_stale_caches as _invalidate_stale_caches

__version__ = "0.1.0"

# name -> module defining it (imported lazily by __getattr__)
_API = {
    "ContactModel": "kneesim.contact.base",
    "ContactSpec": "kneesim.contact.spec",
    "ImplantSpec": "kneesim.contact.spec",
    "build_contact_model": "kneesim.contact.spec",
    "build_implant": "kneesim.contact.spec",
    "EFContactModel": "kneesim.contact.ef",
    "EFParameters": "kneesim.contact.ef",
    "MachineParameters": "kneesim.dynamics.machine",
    "LoadProfile": "kneesim.dynamics.profile",
    "builtin_profile": "kneesim.dynamics.profile",
    "load_profile_csv": "kneesim.dynamics.profile",
    "Restraint": "kneesim.dynamics.restraints",
    "restraint_by_name": "kneesim.dynamics.restraints",
    "SimulationResult": "kneesim.dynamics.result",
    "simulate": "kneesim.dynamics.simulate",
    "SimulationError": "kneesim.dynamics.simulate",
    "write_simulation_outputs": "kneesim.dynamics.output",
    "SurrogateContactModel": "kneesim.surrogate.model",
    "load_surrogate": "kneesim.surrogate.model",
    "save_surrogate": "kneesim.surrogate.model",
    "FallbackContactModel": "kneesim.surrogate.fallback",
    "BuildSettings": "kneesim.surrogate.build",
    "build_surrogate": "kneesim.surrogate.build",
    "StudySettings": "kneesim.study.reproduce",
    "reproduce": "kneesim.study.reproduce",
}

__all__ = ["__version__", *_API]


def __getattr__(name):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'kneesim' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


# Before any module compiles: numba's caches do not notice edits to the modules a cached function
# calls into (see kneesim._numba_cache).
_invalidate_stale_caches(_Path(__file__).resolve().parent)
# Before any module declares a compiled function: 512-bit vectors on AVX-512 CPUs (why, and how
# to opt out: kneesim._jit_vectors).
_jit_vectors.configure()
