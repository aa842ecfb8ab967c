"""The panel's recipe knobs as a validated ``aclkit.recipe.Recipe`` (no bpy).

A knob overrides one key of a base recipe (a name from ``datasets/recipes``
or a YAML path); every other key keeps the base recipe's value, so the
resolved recipe is exactly what ``make dataset RECIPE=<resolved yaml>`` reads.
Validation is ``aclkit.recipe``'s own; its errors are re-worded to name the
knob (its label in the panel) as well as the recipe key.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from typing import Any

from aclkit import recipe as recipes
from aclkit.fileio import FormatError
from aclkit.recipe import Recipe, SceneSpec

WHERE = "Blender panel"  # the "file" named in recipe errors raised for knob values


@dataclass(frozen=True)
class Knob:
    key: str  # dotted recipe key
    label: str  # the panel's label
    kind: type  # int or float


# Panel property name -> recipe key. Order is the panel's order.
KNOBS: dict[str, Knob] = {
    "seed": Knob("seed", "Seed", int),
    "rooms_min": Knob("scene.rooms_min", "Rooms min", int),
    "rooms_max": Knob("scene.rooms_max", "Rooms max", int),
    "area_min_m2": Knob("scene.area_min_m2", "Area min", float),
    "area_max_m2": Knob("scene.area_max_m2", "Area max", float),
    "area_mean_train_m2": Knob("scene.area_mean_train_m2", "Mean area (train)", float),
    "area_mean_test_m2": Knob("scene.area_mean_test_m2", "Mean area (test)", float),
    "textureless_wall_fraction": Knob("scene.textureless_wall_fraction", "Textureless walls", float),
    "repetition": Knob("scene.repetition", "Repetition", float),
    "clutter": Knob("scene.clutter", "Clutter", float),
}
SPLITS = recipes.SPLITS


class KnobError(ValueError):
    """An invalid knob value; ``knob`` is the panel property (or "recipe", "name", "index")."""

    def __init__(self, knob: str, message: str):
        self.knob = knob
        super().__init__(message)


def _get(data: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        data = data[part]
    return data


def _set(data: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        data = data[part]
    data[last] = value


def as_decimal(value: float) -> float:
    """A Blender float property's value as the decimal the user typed.

    Blender keeps float properties in single precision, so 0.7 comes back as
    0.699999988; six significant digits (float32's guaranteed round trip)
    recover 0.7, which keeps the recipe equal to its YAML and the scene equal
    to the command line's.
    """
    return float(f"{float(value):.6g}")


def load_base(base: str) -> Recipe:
    """The base recipe (name or YAML path); a bad one is a KnobError on the "recipe" field."""
    try:
        return recipes.load_recipe(base.strip())
    except FormatError as e:
        raise KnobError("recipe", f"Recipe: {e}") from e


def knob_values(recipe: Recipe) -> dict[str, int | float]:
    """The knobs' values in ``recipe`` (to load a recipe into the panel)."""
    data = recipes.to_dict(recipe)
    return {prop: _get(data, k.key) for prop, k in KNOBS.items()}


def resolve(base: str, name: str, values: dict[str, Any]) -> Recipe:
    """The base recipe with the knob ``values`` (panel property -> value) and ``name`` (empty: the base's)."""
    recipe = load_base(base)
    data = recipes.to_dict(recipe)
    for prop, value in values.items():
        knob = KNOBS[prop]
        _set(data, knob.key, int(value) if knob.kind is int else as_decimal(value))
    data["name"] = name.strip() or recipe.name
    try:
        return recipes.validate(recipes.from_dict(Recipe, data, WHERE), WHERE)
    except FormatError as e:
        raise knob_error(e) from e


def knob_error(e: FormatError) -> KnobError:
    """Re-word a recipe validation error so it names the knob."""
    m = re.search(r"key '([^']+)'", e.problem)
    key = m.group(1) if m else ""
    for prop, knob in KNOBS.items():
        if knob.key == key:
            return KnobError(prop, f"{knob.label} ({key}): {e.problem.split(': ', 1)[-1]}")
    if key == "name":
        return KnobError("name", f"Name: {e.problem.split(': ', 1)[-1]}")
    return KnobError("recipe", f"Recipe key {key or '?'}: {e.problem}")


def choose_scene(recipe: Recipe, split: str, index: int) -> SceneSpec:
    """The recipe's scene ``<name>-<split>-<index>`` with the seed ``make dataset`` gives it."""
    if split not in SPLITS:
        raise KnobError("split", f"Split: must be one of {SPLITS}, got {split!r}")
    count = recipe.splits.count(split)
    if not 0 <= index < count:
        raise KnobError("index", f"Scene: the recipe has {count} {split} scene(s), so the index must lie in "
                                 f"0..{count - 1}, got {index}" if count else
                        f"Scene: the recipe has no {split} scenes; choose another split")
    return next(s for s in recipes.scene_specs(recipe) if s.split == split and s.index == index)


def digest(recipe: Recipe) -> str:
    """Short hash of the resolved recipe: names the add-on's work folder for it."""
    text = json.dumps(recipes.to_dict(recipe), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]
