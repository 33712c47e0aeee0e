"""The simulator's equations as Python callables, for scipy's solvers and the static solve.

One job: wrap the compiled equations (:mod:`kneesim.dynamics.compiled`: load profile,
equations of motion and the 5x5 solve - the implementation the compiled integrator uses) as
the right-hand side, Jacobian and static residual that scipy's ``OdeSolver`` classes and
``least_squares`` call, with the contact model evaluated from Python and its evaluations
counted by purpose.

The relative pose and the restraint springs are the compiled ones too (``relative_pose_into``,
``restraint_loads``): the static start, the scipy path and the compiled integrator evaluate the
same bits. The numpy :func:`kneesim.dynamics.machine.relative_pose` and
:class:`kneesim.dynamics.restraints.Restraint` methods are the public reference functions those
are tested against (they round the degree conversion as ``x * (180 / pi)``, the compiled ones as
``x * 180 / pi``: equal to the last bit or two).
"""

from __future__ import annotations

import numpy as np

from kneesim.contact.base import LayerPenetrationError
from kneesim.dynamics import compiled

# Scale of the state for tolerances and finite differences: [a, m mm, psi rad, s mm, phi rad].
_Q_SCALE = np.array([1.0, 1.0, 0.02, 1.0, 0.02])
_FD_STEP = 1e-6 * _Q_SCALE * 10  # 1e-5 mm, 2e-7 rad: far above round-off, far below contact size
_RESIDUAL_SCALE = np.array([1.0, 1.0, 50.0, 1.0, 50.0])  # N, N, N mm -> N at 50 mm, ...


class SimulationError(RuntimeError):
    """A simulation that cannot start (no static equilibrium, bad settings)."""


class _Diverged(Exception):
    pass


class _Counter:
    """Counts contact-model evaluations by purpose (integration, Jacobian, set-up, output)."""

    def __init__(self, model):
        self.model = model
        self.counts = {"rhs": 0, "jacobian": 0, "equilibrium": 0, "output": 0}

    def loads(self, pose, purpose: str) -> np.ndarray:
        self.counts[purpose] += 1
        try:
            out = np.asarray(self.model.loads(pose), dtype=float)
        except LayerPenetrationError as exc:  # a named stop, like a runaway
            raise _Diverged(str(exc)) from None
        if out.shape != (6,) or not np.all(np.isfinite(out)):
            raise _Diverged(f"contact model returned loads {out!r} at pose {np.round(pose, 5)}")
        return out


class _System:
    """The right-hand side ``dy/dt`` of ``y = [q (5), u (5)]`` (units of machine.py), its
    Jacobian and the static residual, as Python callables: the compiled equations of
    :mod:`kneesim.dynamics.compiled` on a packed run without contact data, with the contact
    model called from Python through ``counter``. ``profile`` without a packable spline is
    resampled (:func:`packable_profile`), as for the compiled integrator."""

    def __init__(self, counter, profile, machine, restraint):
        self.counter = counter
        self.profile = profile
        self.restraint = restraint
        self.data = compiled.pack_run(packable_profile(profile)[0], machine, restraint)
        self._cache_key = None
        self._cache_loads = None
        self._inputs_t = None
        self._inputs = np.empty(6)

    def inputs(self, t) -> np.ndarray:
        """Profile inputs (6,) at ``t``: flexion (rad, rad/s, rad/s^2), axial N, AP N, IE N·mm
        (:func:`kneesim.dynamics.compiled.profile_inputs`; read-only for callers).

        Cached for the last ``t``: the integrator's Newton iterations and the Jacobian call the
        right-hand side many times at one time."""
        if t != self._inputs_t:
            compiled.profile_inputs(t, self.data, self._inputs)
            self._inputs_t = t
        return self._inputs

    def flexion(self, t):
        """(theta rad, rad/s, rad/s^2) at ``t``."""
        inp = self.inputs(t)
        return float(inp[0]), float(inp[1]), float(inp[2])

    @staticmethod
    def pose(q, theta) -> np.ndarray:
        """Relative pose (6,) [mm, deg] of machine coordinates ``q`` (5,) at flexion ``theta`` rad."""
        pose = np.empty(6)
        compiled.relative_pose_into(np.asarray(q, dtype=float), float(theta), pose)
        return pose

    def applied(self, t, q) -> np.ndarray:
        """Generalized applied inputs (3,) [axial N, AP N, IE N·mm] incl. restraint springs."""
        inp = self.inputs(t)
        f_ap, t_ie = compiled.restraint_loads(np.asarray(q, dtype=float), self.data)
        return np.array([inp[3], inp[4] + f_ap, inp[5] + t_ie])

    def contact(self, t, q, theta):
        key = (t, *q)
        if key == self._cache_key:
            return self._cache_loads
        loads = self.counter.loads(self.pose(q, theta), "rhs")
        self._cache_key, self._cache_loads = key, loads
        return loads

    def accel(self, t, q, u, loads):
        """du/dt (5,) at ``t`` for coordinates ``q``, speeds ``u`` and contact ``loads`` (6,)."""
        dy = np.empty(10)
        compiled.accelerations_from_applied(self.inputs(t), np.concatenate([q, u]), loads, self.applied(t, q),
                                            self.data, dy)
        return dy[5:]

    def rhs(self, t, y):
        y = np.asarray(y, dtype=float)
        inp = self.inputs(t)
        loads = self.contact(t, y[:5], inp[0])
        dy = np.empty(10)
        compiled.accelerations_from_applied(inp, y, loads, self.applied(t, y[:5]), self.data, dy)
        return dy

    def jacobian(self, t, y):
        """(10, 10) Jacobian: contact loads differenced in q (5 evaluations), the cheap rest
        differenced with the loads linearised."""
        q, u = y[:5], y[5:]
        theta = self.inputs(t)[0]
        L0 = self.contact(t, q, theta)
        dL = np.empty((6, 5))
        for j in range(5):
            qj = q.copy()
            qj[j] += _FD_STEP[j]
            dL[:, j] = (self.counter.loads(self.pose(qj, theta), "jacobian") - L0) / _FD_STEP[j]
        a0 = self.accel(t, q, u, L0)
        J = np.zeros((10, 10))
        J[:5, 5:] = np.eye(5)
        for j in range(5):
            qj = q.copy()
            qj[j] += _FD_STEP[j]
            J[5:, j] = (self.accel(t, qj, u, L0 + dL[:, j] * _FD_STEP[j]) - a0) / _FD_STEP[j]
            uj = u.copy()
            hu = 1e-6 * (1.0 + abs(u[j]))
            uj[j] += hu
            J[5:, 5 + j] = (self.accel(t, q, uj, L0) - a0) / hu
        return J

    def static_residual(self, t, q):
        """Generalized force (5,) at rest (u = 0, qdd = 0), scaled to N."""
        inp = self.inputs(t)
        q = np.asarray(q, dtype=float)
        loads = self.counter.loads(self.pose(q, inp[0]), "equilibrium")
        f = np.empty(5)
        compiled.forcing_from_applied(inp, np.concatenate([q, np.zeros(5)]), loads, self.applied(t, q), self.data, f)
        return f / _RESIDUAL_SCALE


def packable_profile(profile):
    """``(profile, how)``: a :class:`kneesim.dynamics.profile.LoadProfile` as it is (its spline
    is packed exactly), any other profile (``at``, ``flexion``, ``period_s``) resampled
    (:func:`_resampled`); ``how`` says which, for the run's settings."""
    from kneesim.dynamics.profile import LoadProfile

    if isinstance(profile, LoadProfile):
        return profile, "spline"
    return _resampled(profile), "resampled: periodic cubic spline through 401 samples per cycle"


def _resampled(profile):
    """A LoadProfile through 401 samples per cycle of a profile that only offers ``at`` and
    ``flexion`` (exact for constant or cubic-spline-like inputs)."""
    from kneesim.dynamics.profile import LoadProfile

    pct = np.linspace(0.0, 100.0, 401)
    t = pct / 100.0 * float(profile.period_s)
    cols = [np.array([float(profile.at(ti)[k]) for ti in t]) for k in range(4)]
    return LoadProfile(pct, *cols, name=getattr(profile, "name", type(profile).__name__),
                       source="resampled by kneesim.dynamics.simulate", period_s=float(profile.period_s))
