"""Process-level set-up for the compiled packages, done in one place.

Mitsuba's ``llvm_ad_rgb`` variant needs a system libLLVM; LLVM 15 aborts in
the path integrator, LLVM 19 (Debian's libllvm19) works. Dr.Jit finds it
through ``DRJIT_LIBLLVM_PATH``, which must be set before ``import mitsuba``.
"""

from __future__ import annotations

import glob
import os

LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
                   "/usr/lib/aarch64-linux-gnu/libLLVM-19.so", "/usr/lib/llvm-19/lib/libLLVM-19.so")


def find_libllvm() -> str | None:
    """Path of an LLVM 19 shared library, or None."""
    for path in LLVM_CANDIDATES:
        if os.path.isfile(path):
            return path
    found = sorted(glob.glob("/usr/lib/*/libLLVM*19*.so*"))
    return found[0] if found else None


def import_mitsuba(variant: str | None = None):
    """Import mitsuba with LLVM configured and a variant set (CUDA when available, else LLVM)."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = find_libllvm()
        if lib is None:
            raise RuntimeError("Mitsuba's LLVM backend needs LLVM 19 (Debian package libllvm19); "
                               "run `make install` or set DRJIT_LIBLLVM_PATH")
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    import mitsuba as mi

    if variant is None:
        variant = "cuda_ad_rgb" if "cuda_ad_rgb" in mi.variants() and _has_cuda() else "llvm_ad_rgb"
    mi.set_variant(variant)
    return mi


def _has_cuda() -> bool:
    try:
        import drjit as dr

        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:  # no driver, no device: the CPU backend it is
        return False
