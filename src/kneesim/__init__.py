"""kneesim: fast dynamic simulation of total knee replacement contact.

Data flow: geometry -> contact model (EF or Kriging surrogate) -> Stanmore simulator -> study.
Frames, units and sign conventions: docs/conventions.md (implemented in
:mod:`kneesim.geometry.pose`).
"""

__version__ = "0.1.0"
