"""Core of the toolkit: conventions, dataset format, recipes, command line (no bpy)."""

import os

# Open3D loads an older TBB than numba's TBB threading layer accepts; numba
# would then warn and fall back to OpenMP anyway. Choose OpenMP up front
# (before any numba import: every package imports aclkit first).
os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
