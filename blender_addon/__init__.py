"""aclkit scene generator: a Blender extension that drives ``pipeline/`` (see README.md beside this file).

A sidebar panel in the 3D viewport (tab "aclkit") with the recipe knobs and
five actions: Generate scene, Show traversable map, Plan scan, Render basis
stream, Export scene. The work is done by the same stages as ``make
dataset`` (``orchestrate.build``), each in a worker process.

Installed from the zip that ``make addon`` builds, the extension carries a
copy of ``aclkit``, ``pipeline`` and ``policy`` in ``vendor/`` and the
third-party packages they import as wheels (``blender_manifest.toml``).
Imported from a source checkout (the tests), it uses the checkout's packages.
Blender installs extensions as ``bl_ext.<repository>.<id>``, so every import
inside the add-on is relative.
"""

from __future__ import annotations

import sys

from . import ops, props, ui

_MODULES = (props, ops, ui)
_added_path: str | None = None


def register() -> None:
    global _added_path
    root = str(ops.code_root())
    if root not in sys.path:  # the vendored packages win over anything else named aclkit
        sys.path.insert(0, root)
        _added_path = root
    for module in _MODULES:
        module.register()


def unregister() -> None:
    global _added_path
    for module in reversed(_MODULES):
        module.unregister()
    if _added_path is not None and _added_path in sys.path:
        sys.path.remove(_added_path)
    _added_path = None
