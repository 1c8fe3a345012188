"""Option descriptors: one table row per scene key (type, default, unit, range, choices, help).

The table in :mod:`flipfem.scene` and the parameter tables of the initial conditions in
:mod:`flipfem.problems.conditions` are lists of :class:`Option`. Everything that reads a scene
(validation, the generated ``docs/scenes.md``, ``--set`` overrides, the effective ``scene.toml``
written beside every run) is driven by these rows, so a key is declared exactly once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

#: Value kinds a key can hold. ``float_list`` etc. are TOML arrays.
KINDS = ("float", "int", "bool", "str", "float_list", "int_list", "bool_list", "str_list")


class SceneError(ValueError):
    """Bad scene input. ``str(err)`` is the one line shown to the user."""

    def __init__(self, where: str, key: str, problem: str):
        self.where, self.key, self.problem = where, key, problem
        super().__init__(f"{where}: {key}: {problem}")


@dataclass(frozen=True)
class Option:
    """One scene key.

    Attributes:
        key: name inside its section.
        kind: one of :data:`KINDS`.
        default: value when the key is absent; ``None`` means "unset" (optional key).
        unit: physical unit in code units (mu0 = 1), or "" when dimensionless.
        help: one-line description.
        choices: allowed values (for lists: allowed elements).
        lo, hi: allowed range of numbers (for lists: of every element).
        lo_open, hi_open: whether the bounds are excluded.
        length: allowed list lengths, e.g. ``(2, 3)``; ``"dim"`` means the mesh dimension.
    """

    key: str
    kind: str
    default: Any
    help: str
    unit: str = ""
    choices: tuple | None = None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    length: tuple[int, ...] | str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise TypeError(f"option {self.key}: unknown kind {self.kind}")

    # -- description used in error messages and in the docs ---------------------------------
    def allowed(self) -> str:
        """Human-readable description of the allowed values."""
        base = {"float": "a number", "int": "an integer", "bool": "true or false",
                "str": "a string"}[self.kind.removesuffix("_list")]
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.lo is not None or self.hi is not None:
            lo = "" if self.lo is None else f"{self.lo:g} {'<' if self.lo_open else '<='} "
            hi = "" if self.hi is None else f" {'<' if self.hi_open else '<='} {self.hi:g}"
            parts.append(f"{lo}value{hi}")
        what = base if not parts else f"{base}, " + ", ".join(parts)
        if self.kind.endswith("_list"):
            n = self.length
            if n == "dim":
                count = "one per mesh direction"
            elif n:
                count = " or ".join(str(i) for i in n) + " entries"
            else:
                count = "any length"
            what = f"a list ({count}) of {what.replace('a number', 'numbers')}"
        return what

    # -- checking -----------------------------------------------------------------------------
    def check(self, value: Any, where: str, name: str, dim: int | None = None) -> Any:
        """Return ``value`` converted to the option's kind, or raise :class:`SceneError`."""
        if self.kind.endswith("_list"):
            if not isinstance(value, list):
                raise SceneError(where, name, f"got {_show(value)}; allowed: {self.allowed()}")
            n = self.length
            if n == "dim" and dim is not None and len(value) != dim:
                raise SceneError(where, name, f"got {len(value)} entries for a {dim}D mesh; "
                                 f"allowed: {self.allowed()}")
            if isinstance(n, tuple) and len(value) not in n:
                raise SceneError(where, name,
                                 f"got {len(value)} entries; allowed: {self.allowed()}")
            return tuple(self._scalar(v, where, name) for v in value)
        return self._scalar(value, where, name)

    def _scalar(self, v: Any, where: str, name: str) -> Any:
        kind = self.kind.removesuffix("_list")
        bad = SceneError(where, name, f"got {_show(v)}; allowed: {self.allowed()}")
        if kind == "bool":
            if not isinstance(v, bool):
                raise bad
        elif kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise bad
        elif kind == "float":
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise bad
            v = float(v)
            if not math.isfinite(v):
                raise bad
        elif kind == "str" and not isinstance(v, str):
            raise bad
        if self.choices is not None and v not in self.choices:
            raise bad
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            raise bad
        if self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)):
            raise bad
        return v


def _show(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "a table"
    return str(v)


def toml_value(v: Any) -> str:
    """Format a scene value as TOML (the subset the option kinds use)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} as TOML")
