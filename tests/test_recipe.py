"""Recipes: strict typed loading, every embedded recipe valid, deterministic scene lists."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from aclkit import recipe as recipes
from aclkit.fileio import FormatError
from policy.agent.env import Revisits


def test_embedded_recipes_load_and_validate():
    names = recipes.available_recipes()
    assert {"mini", "acl-synthetic", "stress"} <= set(names)
    for name in names:
        r = recipes.load_recipe(name)
        assert r.name == name


def test_acl_synthetic_has_the_papers_split_and_a_validation_split():
    r = recipes.load_recipe("acl-synthetic")
    assert (r.splits.train, r.splits.val, r.splits.test) == (15, 5, 20)
    assert (r.scene.area_min_m2, r.scene.area_max_m2) == (25.0, 75.0)


def test_scene_list_is_deterministic_and_distinct():
    r = recipes.load_recipe("acl-synthetic")
    a, b = recipes.scene_specs(r), recipes.scene_specs(recipes.load_recipe("acl-synthetic"))
    assert a == b and len(a) == 40
    assert len({s.seed for s in a}) == 40 and len({s.scene_id for s in a}) == 40
    assert [s.split for s in a] == ["train"] * 15 + ["val"] * 5 + ["test"] * 20
    r.seed += 1
    assert {s.seed for s in recipes.scene_specs(r)}.isdisjoint({s.seed for s in a})


def test_adding_a_validation_split_keeps_every_train_and_test_scene():
    # Each split has its own seed stream, so a recipe's train and test scenes do not move when val scenes are
    # added: a dataset built before the validation split keeps its scenes.
    r = recipes.load_recipe("acl-synthetic")
    with_val = {s.scene_id: s.seed for s in recipes.scene_specs(r) if s.split != "val"}
    r.splits.val = 0
    assert {s.scene_id: s.seed for s in recipes.scene_specs(r)} == with_val
    with pytest.raises(ValueError, match="split must be one of"):
        r.splits.count("validation")


def write(tmp_path, data) -> str:
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


@pytest.mark.parametrize("data, message", [
    ({"name": "x", "sceen": {}}, r"unknown key\(s\) \['sceen'\]"),
    ({"name": "x", "scene": {"rooms_maxx": 2}}, r"unknown key\(s\) \['scene.rooms_maxx'\]"),
    ({"name": "x", "scene": {"rooms_max": 2.5}}, "key 'scene.rooms_max': expected an integer"),
    ({"name": "x", "scene": {"clutter": "lots"}}, "key 'scene.clutter': expected a number"),
    ({"name": "x", "scan": {"sparse": "yes"}}, "key 'scan.sparse': expected true or false"),
    ({"name": "x", "scene": {"rooms_max": 7}}, "key 'scene.rooms_min'"),
    ({"name": "x", "scene": {"doorway_width_min": 0.5}}, "at least 0.8 m"),
    ({"name": "x", "map": {"resolution_m": 0.1}}, "1-5 cm"),
    ({"name": "x", "splits": {"train": 0, "test": 0}}, "at least one scene"),
    ({"name": "x", "splits": {"train": 1, "val": -1}}, "counts must be >= 0"),
    ({"description": "no name"}, "name"),
    ([1, 2], "must be a mapping"),
])
def test_bad_recipes_name_the_file_and_key(tmp_path, data, message):
    path = write(tmp_path, data)
    with pytest.raises(FormatError, match=message) as err:
        recipes.load_recipe(path)
    assert str(err.value).startswith(path)


def test_unknown_recipe_name_lists_the_available_ones():
    with pytest.raises(FormatError, match="available: .*mini"):
        recipes.load_recipe("nope")


def test_defaults_fill_in(tmp_path):
    r = recipes.load_recipe(write(tmp_path, {"name": "tiny"}))
    assert r.render.width == 640 and r.map.agent_radius_m == 0.2 and r.scan.keyframe_rotation_deg == 60.0


def test_enum_options_load_by_value_and_name_the_key_when_wrong(tmp_path):
    """A typed option (an enum field, e.g. EnvConfig.revisits) reads from its YAML value; a wrong value is a
    FormatError naming the file and the key; writing it back gives the plain value."""
    from aclkit import fileio
    from aclkit.recipe import from_dict

    path = tmp_path / "options.yaml"
    assert from_dict(Options, {"revisits": "live"}, path).revisits is Revisits.LIVE
    with pytest.raises(FormatError, match="revisits") as e:
        from_dict(Options, {"revisits": "sometimes"}, path)
    assert str(path) in str(e.value)
    fileio.write_yaml(path, dataclasses.asdict(Options(Revisits.LIVE)))
    assert fileio.read_yaml(path) == {"revisits": "live"}


@dataclasses.dataclass(frozen=True)
class Options:  # the enum test's configuration (module level: its annotation must resolve)
    revisits: Revisits = Revisits.FROZEN
