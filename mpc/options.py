"""Typed option tables of the solver backends.

A backend declares its options once as an :class:`OptionTable` of
:class:`Option` entries: type, default, help and where the value goes in the
solver's own option dictionary (``target``, a dotted path such as
``"ipopt.max_iter"``, one per solver plugin when a backend drives several).
Shared entries are declared once and tables extend each other
(:meth:`OptionTable.extend`), as CasADi's option tables inherit. Validation
rejects unknown keys (with "did you mean ..."), wrong types (TypeError) and
values out of range or not among the choices (ValueError).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import numpy as np

from .errors import OptionTypeError


@dataclass(frozen=True)
class Option:
    """One declared option.

    Attributes
    ----------
    type : type
        ``float`` (positive and finite), ``int`` (>= ``minimum``), ``bool`` or ``str``.
    default : Any
    help : str
    target : str, tuple, mapping or None
        Where the value goes in the solver's option dictionary: a dotted path
        (``"ipopt.max_iter"``) or a tuple of them, a mapping from solver plugin
        to such paths (a plugin not in it does not take the option), or None
        for an option the library itself acts on (warm starts, code generation).
    minimum : int
        Smallest allowed value of an ``int`` option.
    choices : tuple or None
        Allowed values of a ``str`` option.
    """

    type: type
    default: Any
    help: str
    target: str | tuple[str, ...] | Mapping[str, str | tuple[str, ...]] | None = None
    minimum: int = 0
    choices: tuple[str, ...] | None = None

    def targets_for(self, plugin: str) -> tuple[str, ...]:
        """The dotted paths of this option in ``plugin``'s options (empty: not passed to it)."""
        target = self.target.get(plugin) if isinstance(self.target, Mapping) else self.target
        if target is None:
            return ()
        return (target,) if isinstance(target, str) else tuple(target)


class OptionTable(Mapping[str, Option]):
    """An immutable name -> :class:`Option` table."""

    def __init__(self, entries: Mapping[str, Option] | None = None, **more: Option) -> None:
        self._entries: dict[str, Option] = {**(entries or {}), **more}

    def __getitem__(self, key: str) -> Option:
        return self._entries[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"OptionTable({', '.join(self._entries)})"

    def extend(self, **more: Option) -> OptionTable:
        """A new table with this one's entries and ``more`` (which may override them)."""
        return OptionTable(self._entries, **more)

    def defaults(self) -> dict[str, Any]:
        """Every option at its default."""
        return {k: o.default for k, o in self._entries.items()}

    def validate(self, options: Mapping[str, Any] | None, owner: str) -> dict[str, Any]:
        """``options`` checked against the table with defaults filled in.

        Raises
        ------
        ValueError
            An unknown key (with the closest valid ones), or a value out of range.
        OptionTypeError
            A value of the wrong type.
        """
        if options is not None and not isinstance(options, Mapping):
            raise OptionTypeError(f"options of {owner} must be a mapping of option names to values; "
                                  f"got {type(options).__name__}")
        options = dict(options or {})
        unknown = sorted(set(options) - set(self._entries))
        if unknown:
            close = {k: difflib.get_close_matches(k, list(self._entries), n=2) for k in unknown}
            hints = "".join(f" ({k!r}: did you mean {' or '.join(map(repr, c))}?)" for k, c in close.items() if c)
            raise ValueError(f"unknown option(s) {unknown} for {owner}{hints}; allowed: {sorted(self._entries)}")
        return {key: _check(key, opt, options.get(key, opt.default), owner) for key, opt in self._entries.items()}

    def solver_options(self, values: Mapping[str, Any], plugin: str) -> dict[str, Any]:
        """The nested option dictionary for ``plugin`` built from the options that target it."""
        out: dict[str, Any] = {}
        for key, opt in self._entries.items():
            for path in opt.targets_for(plugin):
                *parents, leaf = path.split(".")
                node = out
                for p in parents:
                    node = node.setdefault(p, {})
                node[leaf] = values[key]
        return out


def _check(key: str, opt: Option, value: Any, owner: str) -> Any:
    where = f"option {key!r} of {owner}"
    if opt.type is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise OptionTypeError(f"{where} must be a number; got {value!r}")
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{where} must be a positive finite number; got {value!r}")
        return float(value)
    if opt.type is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise OptionTypeError(f"{where} must be an integer; got {value!r}")
        if value < opt.minimum:
            raise ValueError(f"{where} must be an integer >= {opt.minimum}; got {value!r}")
        return int(value)
    if not isinstance(value, opt.type):
        raise OptionTypeError(f"{where} must be {opt.type.__name__}; got {value!r}")
    if opt.choices is not None and value not in opt.choices:
        raise ValueError(f"{where}={value!r}: expected one of {opt.choices}")
    return value


def nested_get(options: Mapping[str, Any], path: str) -> Any:
    """The value at dotted ``path`` of a nested option dictionary (KeyError when absent)."""
    node: Any = options
    for part in path.split("."):
        node = node[part]
    return node


def merge_options(*dicts: Mapping[str, Any]) -> dict[str, Any]:
    """Nested option dictionaries merged left to right (sub-dictionaries merged, other values replaced)."""
    out: dict[str, Any] = {}
    for d in dicts:
        for key, value in d.items():
            if isinstance(value, Mapping) and isinstance(out.get(key), dict):
                out[key] = merge_options(out[key], value)
            elif isinstance(value, Mapping):
                out[key] = merge_options(value)
            else:
                out[key] = value
    return out
