"""Procedural furniture library, built in code from boxes and curved solids (no downloaded assets).

Every builder takes an explicit numpy Generator and the scene's
``MaterialLibrary`` (through a ``TemplateFactory``) and returns a
``Template``: parts in the local frame of ``pipeline.geometry`` (footprint
[0, w] x [0, d], front towards -y, back at y = d, z up from the floor or, for
wall-hung items, from their lower edge). Parts are plain boxes or
``pipeline.shapes.Solid`` (bevelled, rounded, turned and swept solids).
Templates that are placed several times are identical copies: that is how the
scenes get repetitive objects. ``Group`` bundles templates placed together
(a table with its chairs, a row of identical pictures).

One module per type: ``beds``, ``chairs`` (chairs, stools, office chairs),
``sofas`` (sofas, armchairs), ``tables`` (tables, coffee tables, desks),
``shelves``, ``cabinets`` (sideboards, wardrobes), ``lamps``, ``plants``,
``radiators``, ``curtains``, ``decor`` (pictures, rugs, pillars), ``kitchens``; small
objects (books, vases, bowls, boxes, table lamps, pillows) in ``objects``.
"""

from pipeline.furniture.base import MOUNTS, MaterialLibrary, Template
from pipeline.furniture.factory import TemplateFactory
from pipeline.furniture.groups import (Group, Member, bed_set, desk_set, dining_set, kitchen_set, lounge_set, picture_row,
                                      pillar_row, single)

__all__ = ["MOUNTS", "MaterialLibrary", "Template", "TemplateFactory", "Group", "Member", "single", "dining_set",
           "desk_set", "bed_set", "lounge_set", "kitchen_set", "picture_row", "pillar_row"]
