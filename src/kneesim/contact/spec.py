"""A JSON-able recipe for building an EF contact model, so other processes can rebuild it.

Ray-casting scenes cannot be pickled to worker processes or Dask workers, and a surrogate must
record what it was built from; both use this recipe. ``build_contact_model(spec)`` builds (and,
per process, caches) the model.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class ImplantSpec:
    """kind: ``"builtin"`` (the parametric implant; ``params`` overrides its defaults) or
    ``"files"`` (``femoral``/``insert`` STL paths, ``units`` "mm"|"m", ``seat``, ``mirror``).

    A builtin recipe holds every parameter, the defaults resolved (``params`` names them all
    after construction): the recipe goes into store fingerprints and stage keys, so a default
    that changes in a later kneesim changes them too, and no store built from other geometry is
    reused."""

    kind: str = "builtin"
    params: dict = field(default_factory=dict)
    femoral: str | None = None
    insert: str | None = None
    units: str = "mm"
    seat: bool = False
    mirror: bool = False
    split_z_mm: float | None = None
    axes: str | None = None
    check_orientation: bool = True
    flexion_axis: str | tuple = "auto"
    seat_load_n: float = 5.0

    def __post_init__(self):
        if self.kind == "builtin":
            from kneesim.geometry.parametric import ParametricImplant

            try:
                resolved = asdict(ParametricImplant(**self.params))
            except TypeError as exc:
                raise ValueError(f"ImplantSpec.params: {exc} (the fields of ParametricImplant)") from exc
            object.__setattr__(self, "params", resolved)

    def build(self):
        """The :class:`kneesim.geometry.implant.Implant` this recipe describes, seated at first
        contact if asked (:func:`build_implant` then rests it under load)."""
        if self.kind == "builtin":
            from kneesim.geometry.parametric import ParametricImplant, builtin_implant

            return builtin_implant(ParametricImplant(**self.params))
        if self.kind == "files":
            from kneesim.geometry.mesh_io import load_implant

            return load_implant(
                self.femoral, self.insert, units=self.units, seat=self.seat,
                split_z_mm=self.split_z_mm, mirror=self.mirror, axes=self.axes,
                check_orientation=self.check_orientation,
                flexion_axis=self.flexion_axis if isinstance(self.flexion_axis, str) else tuple(self.flexion_axis),
            )
        raise ValueError(f"implant kind must be 'builtin' or 'files', got {self.kind!r}")


@dataclass(frozen=True)
class ContactSpec:
    """implant: :class:`ImplantSpec`. ef: :class:`kneesim.contact.ef.EFParameters` fields
    (modulus_mpa, poisson, thickness_mm, law, ...; every field after construction, the defaults
    resolved, for the reason :class:`ImplantSpec` gives). grid: elements per compartment (AP, ML)."""

    implant: ImplantSpec = field(default_factory=ImplantSpec)
    ef: dict = field(default_factory=dict)
    grid: tuple[int, int] = (63, 35)

    def __post_init__(self):
        from kneesim.contact.ef import EFParameters

        try:
            resolved = asdict(EFParameters(**self.ef))
        except TypeError as exc:
            raise ValueError(f"ContactSpec.ef: {exc} (the fields of EFParameters)") from exc
        object.__setattr__(self, "ef", resolved)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = list(self.grid)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ContactSpec":
        try:
            implant = dict(d.get("implant", {}))
            if isinstance(implant.get("flexion_axis"), list):
                implant["flexion_axis"] = tuple(implant["flexion_axis"])
            return cls(
                implant=ImplantSpec(**implant),
                ef=dict(d.get("ef", {})),
                grid=tuple(int(v) for v in d.get("grid", (63, 35))),
            )
        except TypeError as exc:
            raise ValueError(f"invalid contact spec {d!r}: {exc}") from exc

    def key(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def build_implant(spec: ContactSpec):
    """The :class:`kneesim.geometry.implant.Implant` of ``spec``: its recipe built and, for
    seated meshes from files, rested under load with ``spec``'s own EF settings (cached per
    process)."""
    return _implant_cached(spec.key())


def build_contact_model(spec: ContactSpec):
    """Build the EF contact model of ``spec`` (cached per process: building costs ~0.1-1 s)."""
    return _build_cached(spec.key())


def _ef_factory(spec: ContactSpec):
    from kneesim.contact.ef import EFContactModel, EFParameters

    params = EFParameters(**spec.ef)
    return lambda implant: EFContactModel.from_implant(implant, grid_shape=spec.grid, params=params)


@functools.lru_cache(maxsize=4)
def _implant_cached(key: str):
    spec = ContactSpec.from_dict(json.loads(key))
    implant = spec.implant.build()
    if spec.implant.kind == "files" and spec.implant.seat:
        from kneesim.contact.seating import seat_under_load

        implant = seat_under_load(implant, _ef_factory(spec), seat_load_n=spec.implant.seat_load_n)
    return implant


@functools.lru_cache(maxsize=4)
def _build_cached(key: str):
    spec = ContactSpec.from_dict(json.loads(key))
    return _ef_factory(spec)(_implant_cached(key))
