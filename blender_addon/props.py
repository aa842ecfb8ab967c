"""The add-on's properties: knobs and results on the Scene (saved in the .blend), job state on the window manager.

Knob defaults are the ``mini`` recipe's values (the default of ``make
dataset``; a test checks they agree). Changing the base recipe loads its
values into the knobs.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty


def _recipe_search(self, context, edit_text):
    try:
        from aclkit.recipe import available_recipes

        return [name for name in available_recipes() if edit_text.lower() in name.lower()]
    except Exception:  # a search field never raises into the interface
        return []


def _recipe_changed(self, context):
    """Load the base recipe's values into the knobs (errors go to the status line; the Load button reports them)."""
    from . import knobs

    try:
        values = knobs.knob_values(knobs.load_base(self.recipe))
    except knobs.KnobError as e:
        self.status = str(e)
        return
    for prop, value in values.items():
        setattr(self, prop, value)
    self.status = f"loaded the knobs of recipe {self.recipe}"


class AclkitSettings(bpy.types.PropertyGroup):
    recipe: StringProperty(name="Recipe", default="mini", search=_recipe_search, update=_recipe_changed,
                           description="Base recipe: a name from datasets/recipes or a path to a recipe YAML; "
                                       "the knobs below override its keys")
    name: StringProperty(name="Name", default="",
                         description="Name of the resolved recipe (and of its scene ids); empty: the base recipe's")
    seed: IntProperty(name="Seed", default=20221023, min=0,
                      description="The recipe's seed; each scene's seed is derived from it, the split and the index")
    split: EnumProperty(name="Split", items=[("train", "Train", "A train scene"),
                                             ("val", "Val", "A validation scene (drawn like a test scene)"),
                                             ("test", "Test", "A test scene")],
                        default="train")
    index: IntProperty(name="Scene", default=0, min=0, description="Index of the scene within its split")
    rooms_min: IntProperty(name="Rooms min", default=1, min=1, max=4)
    rooms_max: IntProperty(name="Rooms max", default=2, min=1, max=4)
    area_min_m2: FloatProperty(name="Area min", default=20.0, min=1.0, soft_max=200.0, precision=1,
                               description="Smallest total floor area of a scene (m²)")
    area_max_m2: FloatProperty(name="Area max", default=30.0, min=1.0, soft_max=200.0, precision=1,
                               description="Largest total floor area of a scene (m²)")
    area_mean_train_m2: FloatProperty(name="Mean area (train)", default=24.0, min=1.0, soft_max=200.0, precision=2,
                                      description="Target mean floor area of the train split (m²)")
    area_mean_test_m2: FloatProperty(name="Mean area (test)", default=24.0, min=1.0, soft_max=200.0, precision=2,
                                     description="Target mean floor area of the test split (m²)")
    textureless_wall_fraction: FloatProperty(name="Textureless walls", default=0.7, min=0.0, max=1.0, precision=3,
                                             description="Fraction of wall area in plain paint")
    repetition: FloatProperty(name="Repetition", default=0.6, min=0.0, max=1.0, precision=3,
                              description="How often furniture comes in identical rows and grids (0..1)")
    clutter: FloatProperty(name="Clutter", default=0.4, min=0.0, max=1.0, precision=3,
                           description="Density of small objects (0..1)")
    output_dir: StringProperty(name="Output", default="//aclkit_data", subtype="DIR_PATH",
                               description="Dataset folder Export writes (like make dataset's OUT); work in "
                                           "progress goes to its hidden .aclkit-work folder")
    export_stages: StringProperty(name="Stages", default="",
                                  description="Stages Export runs, comma-separated as for `aclkit dataset --stages`; "
                                              "empty: all of make dataset's stages")
    # Results, kept in the .blend so a reopened file knows its scene.
    scene_id: StringProperty(name="Scene id", default="")
    scene_dir: StringProperty(name="Scene folder", default="", subtype="DIR_PATH")
    scan_keyframes: IntProperty(name="Keyframes", default=0)
    scan_coverage: FloatProperty(name="Coverage", default=0.0, subtype="FACTOR")
    scan_coverage_target: FloatProperty(name="Coverage target", default=0.0, subtype="FACTOR")
    scan_length_m: FloatProperty(name="Scan path", default=0.0, unit="LENGTH")
    rendered_frames: IntProperty(name="Rendered frames", default=0)
    exported_dir: StringProperty(name="Exported", default="", subtype="DIR_PATH")
    status: StringProperty(name="Status", default="")


class AclkitJobState(bpy.types.PropertyGroup):
    """The running job as the panel shows it (not saved: a job belongs to a session)."""

    running: BoolProperty(default=False, options={"SKIP_SAVE"})
    fraction: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR", options={"SKIP_SAVE"})
    text: StringProperty(default="", options={"SKIP_SAVE"})
    cancel_requested: BoolProperty(default=False, options={"SKIP_SAVE"})


CLASSES = (AclkitSettings, AclkitJobState)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.aclkit = PointerProperty(type=AclkitSettings)
    bpy.types.WindowManager.aclkit_job = PointerProperty(type=AclkitJobState)


def unregister() -> None:
    del bpy.types.WindowManager.aclkit_job
    del bpy.types.Scene.aclkit
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
