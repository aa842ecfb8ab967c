"""The installed stack works on this machine: every pinned package does real work.

These catch a missing system library or a broken pin on a fresh machine
(e.g. Open3D needs libusb, Mitsuba's LLVM backend needs LLVM 19).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

BLOCK_BPY = (
    "import sys, importlib.abc\n"
    "class Block(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name == 'bpy' or name.startswith('bpy.'):\n"
    "            raise ImportError('bpy is not allowed here')\n"
    "sys.meta_path.insert(0, Block())\n"
)


@pytest.mark.parametrize("package", ["aclkit", "orchestrate.cli", "orchestrate.build", "aclkit.exchange", "policy", "eval",
                                     "orchestrate.benchrun"])
def test_training_side_imports_without_bpy(package):
    code = BLOCK_BPY + f"import {package}\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr


def test_only_pipeline_and_addon_mention_bpy():
    offenders = []
    for folder in ("aclkit", "policy", "eval", "benchmarks", "datasets"):
        for p in (REPO / folder).rglob("*.py"):
            text = p.read_text()
            if "import bpy" in text or "from bpy" in text:
                offenders.append(str(p.relative_to(REPO)))
    assert offenders == []


def test_our_datasets_folder_cannot_shadow_huggingface(tmp_path):
    # A regular package named `datasets` later on sys.path must win over our
    # recipes folder even when the repository root comes first.
    fake = tmp_path / "site" / "datasets"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("HF = True\n")
    code = f"import sys; sys.path[:0] = [{str(REPO)!r}]; sys.path.append({str(tmp_path / 'site')!r}); " \
           "import datasets; print(datasets.HF)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and proc.stdout.strip() == "True", proc.stderr
    assert not (REPO / "datasets" / "__init__.py").exists()


def test_bpy_runs_headless_in_a_subprocess():
    code = ("import bpy, sys; bpy.ops.wm.read_factory_settings(use_empty=True); "
            "m = bpy.data.meshes.new('m'); print(bpy.app.version_string, len(bpy.data.meshes))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "5.0.1 1" in proc.stdout, proc.stderr[-2000:]


def test_open3d_raycasts_a_box():
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box(1, 1, 1)))
    rays = o3d.core.Tensor([[0.5, 0.5, 5.0, 0.0, 0.0, -1.0]], dtype=o3d.core.Dtype.Float32)
    assert scene.cast_rays(rays)["t_hit"].numpy()[0] == pytest.approx(4.0)


def test_mitsuba_llvm_renders():
    from aclkit.runtime import import_mitsuba

    mi = import_mitsuba("llvm_ad_rgb")
    scene = mi.load_dict(mi.cornell_box())
    img = np.asarray(mi.render(scene, spp=2))
    assert img.shape[2] == 3 and np.isfinite(img).all() and img.mean() > 0.01


def test_pycolmap_and_openexr_and_rl_stack(tmp_path):
    import gymnasium
    import OpenEXR
    import pycolmap
    import stable_baselines3
    import torch

    assert pycolmap.__version__.startswith("4.2") and torch.__version__.startswith("2.13.0")
    assert gymnasium.__version__ == "1.4.0" and stable_baselines3.__version__.startswith("2.9")
    rec = pycolmap.Reconstruction()
    assert rec.num_images() == 0
    depth = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Z": depth}).write(str(tmp_path / "d.exr"))
    np.testing.assert_array_equal(OpenEXR.File(str(tmp_path / "d.exr")).channels()["Z"].pixels, depth)
    assert torch.nn.Linear(2, 1)(torch.zeros(1, 2)).shape == (1, 1)
