"""What every identification gives back (``spa identify``): one :class:`Identified` per parameter,
keyed by its dotted name in the parameters TOML, so that the stiffness, geometry, mounting and dynamics
identifications all write the same parameters file, each value with its standard deviation and where
it came from."""

from __future__ import annotations

from dataclasses import dataclass

Value = float | list[float] | list[list[float]] | str  # str: a choice, e.g. chamber.dynamics


@dataclass(frozen=True)
class Identified:
    """One identified parameter.

    ``key``: its dotted name in the parameters TOML (``"chamber.stiffness_pa"``, ``"geometry.l0_m"``);
    ``value``: in the TOML's units and shape; ``std``: its standard deviation in the same shape (None
    where the method gives none); ``source``: one line, what it was identified from and how (e.g.
    ``"settled holds, camera: 36 holds, PCHIP"``).
    """

    key: str
    value: Value
    std: Value | None
    source: str
