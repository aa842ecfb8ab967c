"""`make addon`: build the installable Blender extension zip (run with the project's .venv Python).

    .venv/bin/python blender_addon/build_addon.py [--out dist/aclkit-<version>-<platform>.zip]

Steps:

1. **Vendor the code.** The zip carries ``vendor/`` with ``aclkit/``, ``pipeline/``,
   ``policy/`` (code and shipped artifacts) and ``datasets/recipes/`` (so
   ``aclkit.recipe`` finds the recipes relative to itself, as in the repository).
2. **Find the third-party distributions the stages load.** Starting from the
   add-on's modules and every ``make dataset`` stage (``aclkit.stages.SCENE_STAGES``),
   the project's modules are followed statically through every import,
   including those inside functions (the stages import Open3D, Mitsuba and
   matplotlib lazily); each third-party module so named is then imported in
   a probe process of this venv, and every distribution that import loads is
   bundled. Blender installs exactly the wheels a manifest lists, without
   resolving dependencies, so the list must be closed under what is actually
   imported. Declared but unimported requirements (Open3D's notebook and web
   extras: nbformat, ipywidgets, ...) are left out; the tests run every stage
   with nothing but these wheels, bpy and numpy.
3. **Pin and fetch the wheels.** Each distribution is taken at the version
   installed in this venv (the tested pins of ``requirements-lock.txt``) as a
   binary wheel for this interpreter and platform (``pip download --no-deps``,
   cached in ``build/blender_addon/wheels``, so a rebuild is offline). Not
   bundled: numpy and what the ``bpy`` wheel declares (Blender ships them with
   its Python; a second numpy would clash with Blender's own modules).
   Open3D is taken as ``open3d-cpu`` of the same version: the same CPU code
   without the CUDA kernels (105 MB instead of 400 MB), and the tests check
   that scenes built with it equal the command line's.
4. **Build** with Blender's own extension builder (``blender_ext.py build``
   from the bpy package), which validates the manifest and stores the wheels
   uncompressed. The zip is for this platform (``platforms`` in the manifest).

The zip installs offline: Blender unpacks the bundled wheels on install.
"""

from __future__ import annotations

import argparse
import ast
import importlib.metadata as md
import importlib.util
import json
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

ADDON = Path(__file__).resolve().parent
REPO = ADDON.parent
PROJECT = ("aclkit", "pipeline", "policy", "orchestrate")
VENDOR_DATA = {"datasets/recipes": "*.yaml", "policy/artifacts": "*"}
ENTRY_MODULES = ("orchestrate.build", "pipeline.build_scene", "pipeline.blender_scene", "pipeline.render_basis")
# Modules Blender itself provides (besides those the bpy wheel installs).
BLENDER_MODULES = {"bpy", "mathutils", "bmesh", "bpy_extras", "gpu", "gpu_extras", "aud", "bl_math", "idprop",
                   "imbuf", "freestyle", "bl_ui", "bl_operators", "bl_pkg", "_bpy"}
SUBSTITUTES = {"open3d": "open3d-cpu"}  # same version, CPU-only build (see the module docstring)
# Modules the static walk finds on code paths the add-on never takes; each with the reason.
NOT_BUNDLED = {
    "ray": "aclkit.executor imports it only to spread a dataset over a Ray cluster; the add-on builds one scene",
}
DEFAULT_CACHE = REPO / "build" / "blender_addon" / "wheels"
DEFAULT_STAGE = REPO / "build" / "blender_addon" / "stage"


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


# ------------------------------------------------------------------ which code and which distributions


def module_file(name: str) -> Path | None:
    """The project file of module ``name`` (package ``__init__`` or module), or None."""
    base = REPO.joinpath(*name.split("."))
    for p in (base / "__init__.py", base.with_suffix(".py")):
        if p.is_file():
            return p
    return None


def imports_of(path: Path, package: str) -> set[str]:
    """Every module an import statement anywhere in ``path`` names (absolute, dotted; ``from a import b`` adds a.b)."""
    tree = ast.parse(path.read_text(), str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base == "__future__":
                continue
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names if a.name != "*")
    return found


def stage_modules() -> set[str]:
    """Modules of ``aclkit.stages.SCENE_STAGES`` (functions or "module:function" strings)."""
    from aclkit.stages import SCENE_STAGES

    mods = set()
    for fn in SCENE_STAGES.values():
        mods.add(fn.partition(":")[0] if isinstance(fn, str) else fn.__module__)
    return mods


def code_closure() -> tuple[set[str], set[str]]:
    """(project modules reached, other modules named) from the add-on files and the stages."""
    todo = [(p, "blender_addon") for p in sorted(ADDON.glob("*.py")) if p.name != Path(__file__).name]
    seen_files: set[Path] = set()
    project: set[str] = set()
    other: set[str] = set()

    def visit(name: str) -> None:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
            sub = ".".join(parts[:i])
            f = module_file(sub)
            if f is not None and f not in seen_files:
                project.add(sub)
                todo.append((f, sub if f.name == "__init__.py" else sub.rpartition(".")[0]))

    for name in (*ENTRY_MODULES, *sorted(stage_modules())):
        visit(name)
    while todo:
        path, package = todo.pop()
        if path in seen_files:
            continue
        seen_files.add(path)
        for name in imports_of(path, package):
            top = name.split(".")[0]
            if top in PROJECT:
                visit(name)
            elif (top == "blender_addon" or not top or top in sys.stdlib_module_names or top in BLENDER_MODULES
                  or top in NOT_BUNDLED):
                continue
            else:
                other.add(name)
    return project, other


PROBE = r"""
import importlib, json, sys
import importlib.metadata as md
names = json.loads(sys.argv[1])
for name in names:
    try:
        importlib.import_module(name)
    except ImportError:
        parent = name.rpartition(".")[0]
        if not parent:  # a top-level module that is not installed
            raise
        importlib.import_module(parent)  # "from a import b" where b is an attribute
pd = md.packages_distributions()
dists = sorted({d for m in list(sys.modules) for d in pd.get(m.split(".")[0], [])})
print("DISTS " + json.dumps(dists))
"""


def loaded_distributions(modules: set[str]) -> list[str]:
    """Distributions loaded when importing ``modules`` in a fresh process of this interpreter."""
    proc = subprocess.run([sys.executable, "-c", PROBE, json.dumps(sorted(modules))], capture_output=True, text=True,
                          cwd=REPO)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("DISTS ")), None)
    if proc.returncode != 0 or line is None:
        raise RuntimeError(f"import probe failed: {proc.stderr[-2000:]}")
    return json.loads(line[len("DISTS "):])


def provided_by_blender() -> set[str]:
    """numpy, bpy and what the bpy wheel declares: Blender ships these with its own Python."""
    names = {"bpy", "numpy"}
    for req in md.requires("bpy") or []:
        names.add(canonical(re.split(r"[ ;<>=!~\[]", req, maxsplit=1)[0]))
    return {canonical(n) for n in names}


def bundled_distributions() -> list[tuple[str, str]]:
    """(distribution to download, version) for every third-party distribution the stages load."""
    _, other = code_closure()
    skip = provided_by_blender() | {canonical(p) for p in PROJECT} | {"aclkit"}
    out = []
    for dist in loaded_distributions(other):
        if canonical(dist) in skip:
            continue
        version = md.version(dist)
        out.append((SUBSTITUTES.get(canonical(dist), dist), version))
    return sorted(set(out), key=lambda t: canonical(t[0]))


# ------------------------------------------------------------------ wheels


def wheel_matches(path: Path, dist: str, version: str) -> bool:
    name, ver = path.name.split("-")[:2]
    return canonical(name) == canonical(dist) and ver == version


def fetch_wheels(dists: list[tuple[str, str]], cache: Path) -> list[Path]:
    """One wheel per (dist, version), from ``cache`` or downloaded into it (binary, this interpreter and platform)."""
    cache.mkdir(parents=True, exist_ok=True)
    wheels = []
    missing = [(d, v) for d, v in dists if not any(wheel_matches(p, d, v) for p in cache.glob("*.whl"))]
    if missing:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               "--disable-pip-version-check", "-q", "-d", str(cache), *[f"{d}=={v}" for d, v in missing]]
        print(f"downloading {len(missing)} wheel(s): {' '.join(d for d, _ in missing)}", flush=True)
        subprocess.run(cmd, check=True)
    for d, v in dists:
        found = sorted(p for p in cache.glob("*.whl") if wheel_matches(p, d, v))
        if not found:
            raise RuntimeError(f"no wheel of {d}=={v} in {cache}")
        wheels.append(found[-1])
    return wheels


def blender_platform() -> str:
    machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64", "arm64": "arm64"}[platform.machine().lower()]
    system = {"linux": "linux", "darwin": "macos", "win32": "windows"}[sys.platform]
    return f"{system}-{machine}"


# ------------------------------------------------------------------ staging and building


def manifest_with_wheels(text: str, wheels: list[str], platforms: list[str]) -> str:
    """The source manifest with top-level ``wheels`` and ``platforms`` keys (inserted before the first table)."""
    lines = text.splitlines()
    first_table = next(i for i, ln in enumerate(lines) if ln.startswith("["))
    keys = [f"platforms = {json.dumps(platforms)}", "wheels = ["] + [f'  "./wheels/{w}",' for w in wheels] + ["]", ""]
    return "\n".join(lines[:first_table] + keys + lines[first_table:]) + "\n"


def stage(stage_dir: Path, wheels: list[Path]) -> None:
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True)
    for p in ADDON.glob("*.py"):
        if p.name != Path(__file__).name:
            shutil.copy2(p, stage_dir / p.name)
    vendor = stage_dir / "vendor"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for pkg in PROJECT:
        shutil.copytree(REPO / pkg, vendor / pkg, ignore=ignore)
    for folder, pattern in VENDOR_DATA.items():
        for p in (REPO / folder).glob(pattern):
            if p.is_file():
                (vendor / folder).mkdir(parents=True, exist_ok=True)
                shutil.copy2(p, vendor / folder / p.name)
    (stage_dir / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, stage_dir / "wheels" / w.name)
    text = (ADDON / "blender_manifest.toml").read_text()
    (stage_dir / "blender_manifest.toml").write_text(manifest_with_wheels(text, [w.name for w in wheels],
                                                                          [blender_platform()]))


def blender_ext() -> Path:
    """Blender's extension command line tool, from the installed bpy package."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the bpy package is not installed in this Python (run `make install`)")
    root = Path(list(spec.submodule_search_locations)[0])
    found = sorted(root.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise RuntimeError("blender_ext.py not found in the bpy package")
    return found[-1]


def manifest_version() -> str:
    import tomllib

    return tomllib.loads((ADDON / "blender_manifest.toml").read_text())["version"]


def build(out: Path, cache: Path = DEFAULT_CACHE, stage_dir: Path = DEFAULT_STAGE) -> Path:
    dists = bundled_distributions()
    print(f"bundling {len(dists)} distributions: {', '.join(f'{d}=={v}' for d, v in dists)}", flush=True)
    wheels = fetch_wheels(dists, cache)
    stage(stage_dir, wheels)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.unlink(missing_ok=True)
    subprocess.run([sys.executable, str(blender_ext()), "build", "--source-dir", str(stage_dir),
                    "--output-filepath", str(out)], check=True)
    size = out.stat().st_size / 2 ** 20
    print(f"built {out} ({size:.0f} MiB, {len(wheels)} wheels)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="build_addon.py", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None,
                    help="zip to write (default dist/aclkit-<version>-<platform>.zip)")
    ap.add_argument("--wheel-cache", type=Path, default=DEFAULT_CACHE)
    ap.add_argument("--stage-dir", type=Path, default=DEFAULT_STAGE)
    ap.add_argument("--list", action="store_true", help="only print the distributions that would be bundled")
    args = ap.parse_args(argv)
    if args.list:
        for d, v in bundled_distributions():
            print(f"{d}=={v}")
        return 0
    out = args.out or REPO / "dist" / f"aclkit-{manifest_version()}-{blender_platform().replace('-', '_')}.zip"
    build(out, args.wheel_cache, args.stage_dir)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
