"""``TemplateFactory``: one entry point for every furniture type, with unique template keys.

Every random draw comes from the Generator passed to a builder; the types
live in their own modules (``beds``, ``chairs``, ``sofas``, ``tables``,
``shelves``, ``cabinets``, ``lamps``, ``plants``, ``radiators``,
``curtains``, ``decor``, ``kitchens``; small objects in ``objects``).
"""

from __future__ import annotations

import itertools

import numpy as np

from pipeline.furniture import (beds, cabinets, chairs, curtains, decor, kitchens, lamps, plants, radiators, shelves,
                               sofas, tables)
from pipeline.furniture.base import MaterialLibrary, Template
from pipeline.furniture.objects import top_objects


class TemplateFactory:
    """Builds templates with unique keys; ``repetition`` and ``clutter`` are the recipe's knobs (0..1)."""

    def __init__(self, lib: MaterialLibrary, repetition: float, clutter: float) -> None:
        self.lib = lib
        self.repetition = repetition
        self.clutter = clutter
        self._ids = itertools.count()

    def key(self, kind: str) -> str:
        return f"{kind}-{next(self._ids):03d}"

    def top_clutter(self, rng: np.random.Generator, w: float, d: float, z: float, margin: float = 0.05) -> list:
        """Small objects standing on a top at height z inside [0, w] x [0, d]."""
        return top_objects(rng, self.lib, w, d, z, int(rng.binomial(4, self.clutter)), margin)

    def bed(self, rng: np.random.Generator) -> Template:
        return beds.bed(self, rng)

    def sofa(self, rng: np.random.Generator) -> Template:
        return sofas.sofa(self, rng)

    def armchair(self, rng: np.random.Generator) -> Template:
        return sofas.armchair(self, rng)

    def chair(self, rng: np.random.Generator) -> Template:
        return chairs.chair(self, rng)

    def stool(self, rng: np.random.Generator) -> Template:
        return chairs.stool(self, rng)

    def office_chair(self, rng: np.random.Generator) -> Template:
        return chairs.office_chair(self, rng)

    def table(self, rng: np.random.Generator, w: float | None = None, d: float | None = None,
              h: float | None = None) -> Template:
        return tables.table(self, rng, w, d, h)

    def coffee_table(self, rng: np.random.Generator) -> Template:
        return tables.coffee_table(self, rng)

    def desk(self, rng: np.random.Generator) -> Template:
        return tables.desk(self, rng)

    def shelf(self, rng: np.random.Generator) -> Template:
        return shelves.shelf(self, rng)

    def cabinet(self, rng: np.random.Generator, tall: bool = False) -> Template:
        return cabinets.cabinet(self, rng, tall)

    def nightstand(self, rng: np.random.Generator) -> Template:
        return cabinets.nightstand(self, rng)

    def kitchen(self, rng: np.random.Generator, units: int) -> Template:
        return kitchens.kitchen_run(self, rng, units)

    def lamp(self, rng: np.random.Generator) -> Template:
        return lamps.lamp(self, rng)

    def plant(self, rng: np.random.Generator) -> Template:
        return plants.plant(self, rng)

    def radiator(self, rng: np.random.Generator) -> Template:
        return radiators.radiator(self, rng)

    def curtain(self, rng: np.random.Generator) -> Template:
        return curtains.curtain(self, rng)

    def picture(self, rng: np.random.Generator) -> Template:
        return decor.picture(self, rng)

    def rug(self, rng: np.random.Generator) -> Template:
        return decor.rug(self, rng)

    def pillar(self, rng: np.random.Generator, height: float) -> Template:
        return decor.pillar(self, rng, height)
