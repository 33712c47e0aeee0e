"""The one interface every contact model implements: pose in, six loads out, plus the optional
capabilities a model may declare.

Pose and load conventions are in :mod:`kneesim.geometry.pose` and docs/conventions.md.

A model subclasses :class:`ContactModel`, implements ``loads`` and overrides the capabilities it
offers; each default says "not offered" (None), so callers ask the model instead of guessing
from its attributes. Any other object with a ``loads(pose)`` method still works wherever a
contact model is taken (:func:`as_contact_model` wraps it), with no optional capability.
"""

from __future__ import annotations

import numpy as np


class ContactModel:
    """A contact model between femoral component and tibial insert.

    ``loads(pose)`` takes a pose (6,) ``[xt, yt, zt mm, xr, yr, zr deg]`` of the femoral
    component relative to the insert and returns loads (6,) ``[Fx, Fy, Fz N, Tx, Ty, Tz N·mm]``:
    what the insert exerts on the femoral component, in the insert frame, torques about the
    insert-frame origin. Compressive contact gives ``Fy > 0``. Invalid poses raise
    :class:`kneesim.geometry.pose.PoseError`.

    Optional capabilities (override to offer; the defaults return None):

    - :meth:`compiled_contact`: run inside the compiled simulator (no Python per evaluation);
    - :meth:`static_guess`: where a simulation's static-equilibrium search should start;
    - :meth:`max_penetration_ratio`: how deep the femur is in the layer (static analyses reject
      poses through it);
    - :meth:`element_state` with :meth:`compartment_vector`: the per-element state behind the
      loads (pressures, penetrations), for per-compartment outputs and the layer check in one
      evaluation;
    - :meth:`statistics`: counters of the model's own decisions (e.g. how often a surrogate fell
      back to EF), which a simulation reports for its run.
    """

    __slots__ = ()

    def loads(self, pose) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement loads(pose)")

    def compiled_contact(self):
        """``(contact_loads, data)`` to run compiled, or None: ``contact_loads(pose (6,), data
        (k,), out (6,)) -> bool`` a numba function filling ``out`` with the loads from the
        model's packed float64 array ``data`` alone (False = the query was outside the model's
        valid box; counted, not fatal). ``data`` must be a new array per call (runs write
        into copies of it)."""
        return None

    def static_guess(self):
        """Machine coordinates (5,) ``[a mm, m mm, psi rad, s mm, phi rad]`` where a
        simulation's static-equilibrium search should begin (a model valid only in a box), or
        None: search from pose zero."""
        return None

    def max_penetration_ratio(self, pose):
        """Largest penetration over layer thickness, d / h (-), at ``pose`` (6,) [mm, deg]
        (>= 1: the femur went through the layer), or None if the model cannot tell."""
        return None

    def element_state(self, pose):
        """The per-element contact state at ``pose`` (6,) [mm, deg], or None for a model
        without elements. A state has at least ``loads`` (6,) (equal to :meth:`loads`) and
        ``max_penetration_ratio`` (-); the EF model's is
        :class:`kneesim.contact.ef.ContactState`."""
        return None

    def statistics(self):
        """{name: count} of running counters (never decreasing: a caller takes the difference
        over its own calls) of what the model decided per query, or None for a model that
        decides nothing. Simulations report the difference over the run
        (``settings["contact_model_statistics"]``)."""
        return None

    def compartment_vector(self, state) -> np.ndarray:
        """(6,) per-compartment figures of a state from :meth:`element_state`: medial and
        lateral axial force (N), medial and lateral centre of pressure x, z (mm, insert frame),
        in ``kneesim.dynamics.result.COMPARTMENT_COLUMNS`` order. Default: all NaN."""
        return np.full(6, np.nan)


class _LoadsOnly(ContactModel):
    """A :class:`ContactModel` around an object that only promises ``loads(pose)``."""

    __slots__ = ("model",)

    def __init__(self, model):
        self.model = model

    def loads(self, pose) -> np.ndarray:
        return self.model.loads(pose)

    def __repr__(self) -> str:
        return repr(self.model)


def as_contact_model(model) -> ContactModel:
    """``model`` itself if it is a :class:`ContactModel`, else a wrapper offering its
    ``loads(pose)`` and no optional capability. TypeError if it has no ``loads`` method."""
    if isinstance(model, ContactModel):
        return model
    if not callable(getattr(model, "loads", None)):
        raise TypeError(f"a contact model needs a loads(pose) method (kneesim.contact.base.ContactModel); "
                        f"got {type(model).__name__}")
    return _LoadsOnly(model)


def model_name(model) -> str:
    """The class name of ``model``, or of the object a :func:`as_contact_model` wrapper holds."""
    return type(model.model if isinstance(model, _LoadsOnly) else model).__name__


class LayerPenetrationError(ValueError):
    """A pose at which the femur reaches or passes the bottom of the elastic layer
    (penetration >= layer thickness): the elastic-foundation law does not hold there, so the
    model refuses to give loads. ``ratio`` is the largest penetration / thickness (-)."""

    def __init__(self, message: str, ratio: float):
        super().__init__(message)
        self.ratio = float(ratio)
