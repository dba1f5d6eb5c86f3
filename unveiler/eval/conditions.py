"""The paper's evaluation grid: object densities x target occlusion."""

from __future__ import annotations

from dataclasses import dataclass

DENSITIES = ((2, 6), (6, 9), (9, 12))
OCCLUSIONS = ("partial", "full")


@dataclass(frozen=True)
class Condition:
    """One cell of the grid, e.g. ``Condition((9, 12), "full")`` named ``"9-12-full"``."""

    n_objects: tuple[int, int]
    occlusion: str

    @property
    def name(self) -> str:
        return f"{self.n_objects[0]}-{self.n_objects[1]}-{self.occlusion}"

    @classmethod
    def parse(cls, name: str) -> Condition:
        try:
            lo, hi, occlusion = name.split("-")
            return cls((int(lo), int(hi)), occlusion)
        except ValueError:
            raise ValueError(f"a condition is named like '9-12-full', got {name!r}") from None


GRID = tuple(Condition(d, o) for d in DENSITIES for o in OCCLUSIONS)
