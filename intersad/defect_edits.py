"""Defects: how a system differs from its nominal body, written as edits of the body's ``MjSpec``.

An edit is any callable ``spec -> None``; the built-in ones (``geom_radius``, ``geom_length``,
``geom_density``, ``geom_mass``, ``geom_friction``, ``joint_damping``, ``joint_stiffness``,
``actuator_gear``) are small picklable ``SpecEdit`` records that also know how to spread their
parameter for manufacturing tolerance. A ``Defect`` is a named sequence of edits; defects compose
with ``+``. ``defect_from_config`` reads the same from a config: a list of mappings
``{kind, field, names, value | add | scale}``, optionally inside ``{name, mass, edits}``. Edits run
before compiling, so mass and inertia follow the geometry (editing a compiled model's ``geom_size``
would change collisions only).

This module must not compile, simulate, or know which systems carry a defect (the fleet does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import mujoco
import numpy as np

MASS_OPTIONS = (None, "density", "settotalmass")


class DefectError(ValueError):
    """A defect that cannot be applied to a body's spec (unknown name, wrong geom type, ...)."""


def _nan_to_none(x: float):
    return None if np.isnan(x) else float(x)


def _half_length(geom) -> float:
    if not np.isnan(geom.fromto[0]):
        a, b = np.asarray(geom.fromto[:3]), np.asarray(geom.fromto[3:])
        return float(np.linalg.norm(b - a) / 2)
    return float(geom.size[1])


def _set_half_length(geom, value: float) -> None:
    if not np.isnan(geom.fromto[0]):  # a fromto capsule: stretch the segment about its midpoint
        a, b = np.asarray(geom.fromto[:3]), np.asarray(geom.fromto[3:])
        mid, half = (a + b) / 2, (b - a) / 2
        half *= value / np.linalg.norm(half)
        geom.fromto = np.concatenate([mid - half, mid + half])
    else:
        geom.size[1] = value


def _set_index(attr: str, i: int):
    def setter(element, value):
        getattr(element, attr)[i] = value

    return setter


_ROUND = (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)
_ELONGATED = (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)

# (kind, field) -> (getter, setter, geom types it applies to or None)
_FIELDS: dict[tuple[str, str], tuple[Callable, Callable, tuple | None]] = {
    ("geom", "radius"): (lambda g: float(g.size[0]), _set_index("size", 0), _ROUND),
    ("geom", "length"): (_half_length, _set_half_length, _ELONGATED),
    ("geom", "density"): (lambda g: float(g.density), lambda g, v: setattr(g, "density", v), None),
    ("geom", "mass"): (lambda g: _nan_to_none(g.mass), lambda g, v: setattr(g, "mass", v), None),
    ("geom", "friction"): (lambda g: float(g.friction[0]), _set_index("friction", 0), None),
    ("joint", "damping"): (lambda j: float(j.damping[0]), _set_index("damping", 0), None),
    ("joint", "stiffness"): (lambda j: float(j.stiffness[0]), _set_index("stiffness", 0), None),
    ("actuator", "gear"): (lambda a: float(a.gear[0]), _set_index("gear", 0), None),
}


@dataclass(frozen=True)
class SpecEdit:
    """Set, shift or scale one scalar parameter of named spec elements.

    ``kind`` is "geom", "joint" or "actuator"; ``field`` one of the fields of ``_FIELDS``; exactly
    one of ``value`` (set), ``add`` (shift) or ``scale`` (multiply) is given. A geom's "length" is
    MuJoCo's half-length (``size[1]``; a ``fromto`` segment is stretched about its midpoint).
    """

    kind: str
    field: str
    names: tuple[str, ...]
    value: float | None = None
    add: float | None = None
    scale: float | None = None

    def __post_init__(self):
        if (self.kind, self.field) not in _FIELDS:
            raise DefectError(f"unknown edit {self.kind}_{self.field}; known: {sorted(f'{k}_{f}' for k, f in _FIELDS)}")
        names = (self.names,) if isinstance(self.names, str) else tuple(self.names)
        if not names or not all(isinstance(n, str) for n in names):
            raise DefectError(f"{self.kind}_{self.field}: names must be a non-empty sequence of strings, "
                              f"got {self.names!r}")
        object.__setattr__(self, "names", names)
        given = [k for k in ("value", "add", "scale") if getattr(self, k) is not None]
        if len(given) != 1:
            raise DefectError(f"{self.kind}_{self.field}: give exactly one of value, add, scale "
                              f"(got {given or 'none'})")
        number = getattr(self, given[0])
        if not np.isfinite(number):
            raise DefectError(f"{self.kind}_{self.field}: {given[0]}={number} must be finite")

    def __repr__(self) -> str:
        op = next(f"{k}={getattr(self, k)}" for k in ("value", "add", "scale") if getattr(self, k) is not None)
        return f"{self.kind}_{self.field}({list(self.names)}, {op})"

    def _elements(self, spec: mujoco.MjSpec):
        find = getattr(spec, self.kind)
        types = _FIELDS[self.kind, self.field][2]
        for name in self.names:
            element = find(name)
            if element is None:
                known = sorted(e.name for e in getattr(spec, f"{self.kind}s") if e.name)
                raise DefectError(f"{self!r}: no {self.kind} named {name!r} (field 'names'); the body has {known}")
            if types is not None and element.type not in types:
                raise DefectError(f"{self!r}: {self.kind} {name!r} is a {mujoco.mjtGeom(element.type).name}, "
                                  f"field '{self.field}' applies to {[mujoco.mjtGeom(t).name for t in types]}")
            yield name, element

    def __call__(self, spec: mujoco.MjSpec) -> None:
        get, set_, _ = _FIELDS[self.kind, self.field]
        for name, element in self._elements(spec):
            if self.value is not None:
                set_(element, self.value)
                continue
            old = get(element)
            if old is None:
                raise DefectError(f"{self!r}: {self.kind} {name!r} has no explicit {self.field} to shift or scale; "
                                  f"set a value, or scale its density")
            set_(element, old * self.scale if self.scale is not None else old + self.add)

    def read(self, spec: mujoco.MjSpec) -> list[float | None]:
        """The field's value on each named element of ``spec`` (None where it has none of its own: a
        geom whose mass follows its density)."""
        get = _FIELDS[self.kind, self.field][0]
        return [get(element) for _, element in self._elements(spec)]

    def perturb(self, spec: mujoco.MjSpec, rng: np.random.Generator, tolerance: float) -> None:
        """Multiply each element's parameter by 1 + U(-tolerance, tolerance) (manufacturing spread)."""
        get, set_, _ = _FIELDS[self.kind, self.field]
        for _, element in self._elements(spec):
            old = get(element)
            if old is not None:
                set_(element, old * (1.0 + rng.uniform(-tolerance, tolerance)))


def _edit(kind: str, field: str):
    def make(names: str | Iterable[str], *, value: float | None = None, add: float | None = None,
             scale: float | None = None) -> SpecEdit:
        return SpecEdit(kind, field, names, value, add, scale)

    make.__name__ = f"{kind}_{field}"
    make.__doc__ = f"Edit the {field} of the named {kind}s: set ``value``, shift by ``add`` or multiply by ``scale``."
    return make


geom_radius = _edit("geom", "radius")
geom_length = _edit("geom", "length")
geom_density = _edit("geom", "density")
geom_mass = _edit("geom", "mass")
geom_friction = _edit("geom", "friction")
joint_damping = _edit("joint", "damping")
joint_stiffness = _edit("joint", "stiffness")
actuator_gear = _edit("actuator", "gear")


class Defect:
    """A named, ordered composition of spec edits; what makes a system anomalous.

    Args:
        *edits: ``SpecEdit``s, any callables ``spec -> None``, other ``Defect``s or sequences of them
            (flattened in order). User callables must be picklable (module-level) for sharded fleets
            and are not spread by tolerance.
        name: used in error messages and reports.
        mass: "density" (thicker is heavier), "settotalmass" (the body's XML total mass is kept) or
            None (the fleet's setting) for the systems that carry this defect.
    """

    def __init__(self, *edits, name: str = "defect", mass: str | None = None):
        flat: list = []
        for edit in edits:
            if isinstance(edit, Defect):
                flat.extend(edit.edits)
            elif isinstance(edit, (list, tuple)):
                flat.extend(Defect(*edit).edits)
            elif callable(edit):
                flat.append(edit)
            else:
                raise DefectError(f"defect {name!r}: edit {edit!r} is not callable (an edit is spec -> None)")
        if mass not in MASS_OPTIONS:
            raise DefectError(f"defect {name!r}: mass={mass!r} must be one of {MASS_OPTIONS}")
        self.edits, self.name, self.mass = tuple(flat), name, mass

    def apply(self, spec: mujoco.MjSpec) -> None:
        for i, edit in enumerate(self.edits):
            try:
                edit(spec)
            except DefectError as e:  # say which entry of the list failed (a config's index)
                raise DefectError(f"entry {i}: {e}") from e

    def perturb(self, spec: mujoco.MjSpec, rng: np.random.Generator, tolerance: float) -> None:
        """Spread the parameters this defect edits (on any system, normal or not) by ``tolerance``."""
        for edit in self.edits:
            if isinstance(edit, SpecEdit):
                edit.perturb(spec, rng, tolerance)

    def __add__(self, other) -> "Defect":
        other = as_defect(other)
        return Defect(self, other, name=f"{self.name}+{other.name}", mass=self.mass or other.mass)

    def _key(self):
        return self.edits, self.name, self.mass

    def __eq__(self, other) -> bool:
        return isinstance(other, Defect) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        mass = "" if self.mass is None else f", mass={self.mass!r}"
        return f"Defect({', '.join(map(repr, self.edits))}, name={self.name!r}{mass})"


EDIT_KEYS = ("kind", "field", "names", "value", "add", "scale")
DEFECT_KEYS = ("name", "mass", "edits")


def _plain(obj):
    """An OmegaConf container -> plain lists and dicts; anything else unchanged."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
    except ImportError:  # pragma: no cover - omegaconf comes with hydra
        return obj
    if isinstance(obj, (DictConfig, ListConfig)):
        return OmegaConf.to_container(obj, resolve=True)
    return obj


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def edit_from_config(entry: Mapping, where: str = "defect entry 0") -> SpecEdit:
    """One mapping ``{kind, field, names, value | add | scale}`` -> ``SpecEdit``, or a ``DefectError``
    that starts with ``where`` and names the offending field."""
    entry = _plain(entry)
    if not isinstance(entry, Mapping):
        raise DefectError(f"{where}: an edit is a mapping with keys {list(EDIT_KEYS)}, got {entry!r}")
    unknown = [k for k in entry if k not in EDIT_KEYS]
    if unknown:
        raise DefectError(f"{where}, field {unknown[0]!r}: unknown key; an edit has {list(EDIT_KEYS)}")
    for key in ("kind", "field"):
        if key not in entry:
            raise DefectError(f"{where}, field {key!r}: missing (an edit needs kind, field, names)")
        if not isinstance(entry[key], str):
            raise DefectError(f"{where}, field {key!r}: must be a string, got {entry[key]!r}")
    kind, field = entry["kind"], entry["field"]
    if (kind, field) not in _FIELDS:
        raise DefectError(f"{where}, field 'kind'/'field': unknown edit {kind}_{field}; "
                          f"known: {sorted(f'{k}_{f}' for k, f in _FIELDS)}")
    if "names" not in entry:
        raise DefectError(f"{where}, field 'names': missing (the {kind}s to edit)")
    names = entry["names"]
    names = (names,) if isinstance(names, str) else names
    if not isinstance(names, (list, tuple)) or not names or not all(isinstance(n, str) and n for n in names):
        raise DefectError(f"{where}, field 'names': must be a name or a non-empty list of names, "
                          f"got {entry['names']!r}")
    given = [k for k in ("value", "add", "scale") if entry.get(k) is not None]
    if len(given) != 1:
        raise DefectError(f"{where}, field '{'/'.join(given) if given else 'value/add/scale'}': "
                          f"give exactly one of value, add, scale (got {given or 'none'})")
    number = entry[given[0]]
    if not _is_number(number) or not np.isfinite(number):
        raise DefectError(f"{where}, field {given[0]!r}: must be a finite number, got {number!r}")
    return SpecEdit(kind, field, tuple(names), **{given[0]: float(number)})


def defect_from_config(obj, name: str = "defect") -> Defect | None:
    """A defect written in a config -> ``Defect`` (or None).

    Accepts None, a ``Defect``, an edit or a list of edits (as ``as_defect``), where list entries may
    also be mappings ``{kind, field, names, value | add | scale}`` (``edit_from_config``), or a mapping
    ``{name, mass, edits}`` around such a list. OmegaConf containers (a Hydra config's
    ``env.defect``) are converted first. A shipped defect's name is resolved by the caller
    (``intersad.fleet.make_fleet``). Errors are ``DefectError``s naming the entry and the field.
    """
    obj = _plain(obj)
    if isinstance(obj, Mapping):
        unknown = [k for k in obj if k not in DEFECT_KEYS]
        if unknown:
            hint = " (a single edit? put it in a list)" if any(k in EDIT_KEYS for k in obj) else ""
            raise DefectError(f"defect, field {unknown[0]!r}: unknown key; "
                              f"a defect mapping has {list(DEFECT_KEYS)}{hint}")
        name = obj.get("name", name)
        if not isinstance(name, str) or not name:
            raise DefectError(f"defect, field 'name': must be a non-empty string, got {name!r}")
        mass = obj.get("mass")
        if mass not in MASS_OPTIONS:
            raise DefectError(f"defect {name!r}, field 'mass': {mass!r} must be one of {MASS_OPTIONS}")
        edits = obj.get("edits")
        if not isinstance(edits, (list, tuple)) or not edits:
            raise DefectError(f"defect {name!r}, field 'edits': must be a non-empty list of edits, got {edits!r}")
        return Defect(*_entries(edits, f"defect {name!r} entry"), name=name, mass=mass)
    if isinstance(obj, (list, tuple)):
        return Defect(*_entries(obj, "defect entry"), name=name)
    return as_defect(obj)


def _entries(edits, prefix: str) -> list:
    out = []
    for i, entry in enumerate(edits):
        entry = _plain(entry)
        if isinstance(entry, Mapping):
            out.append(edit_from_config(entry, f"{prefix} {i}"))
        elif isinstance(entry, (list, tuple)):
            out.append(defect_from_config(entry))
        elif isinstance(entry, Defect) or callable(entry):
            out.append(entry)
        else:
            raise DefectError(f"{prefix} {i}: {entry!r} is neither an edit mapping "
                              f"{{kind, field, names, value|add|scale}} nor a callable spec -> None")
    return out


def as_defect(defect) -> Defect | None:
    """None, a ``Defect``, one edit, a sequence of edits or a config form (``defect_from_config``)
    -> ``Defect`` (or None)."""
    if defect is None or isinstance(defect, Defect):
        return defect
    defect = _plain(defect)
    if isinstance(defect, (list, tuple, Mapping)):
        return defect_from_config(defect)
    if callable(defect):
        return Defect(defect, name=getattr(defect, "__name__", "defect"))
    raise DefectError(f"cannot make a defect of {defect!r}: give a Defect, an edit (spec -> None), a list of edits "
                      f"or a list of mappings {{kind, field, names, value|add|scale}}")
