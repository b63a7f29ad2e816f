"""Mitsuba/Dr.Jit set-up: the libLLVM to use, the kernel cache, the Mitsuba variant.

Import this module (``ghum_dr`` does it for you) before ``drjit`` or ``mitsuba``: Dr.Jit
picks its LLVM library when it is first imported, and Dr.Jit 1.5 aborts the whole process
with LLVM 15 (``LLVM ERROR: Cannot select ... fminimum``). So, when ``DRJIT_LIBLLVM_PATH``
is unset, we look for ``libLLVM`` >= 16 ourselves and fail with a clear message if none
exists.

Environment variables honoured:

- ``DRJIT_LIBLLVM_PATH``: the libLLVM shared object (left alone when set).
- ``DRJIT_CACHE_DIR``: kernel cache folder (default ``~/.cache/ghum_dr/drjit``).
- ``GHUM_DR_VARIANT``: Mitsuba variant (default ``llvm_ad_rgb``).
"""
from __future__ import annotations

import contextlib
import glob
import os
import re
import sys

MIN_LLVM_MAJOR = 16
DEFAULT_VARIANT = "llvm_ad_rgb"
LLVM_SEARCH_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
)
INSTALL_HINT = (
    "Dr.Jit needs LLVM >= 16. On Debian/Ubuntu run `apt-get install libllvm19` (or run "
    "`make setup`, which does it), or point DRJIT_LIBLLVM_PATH at a libLLVM.so of version >= 16."
)


class BackendError(RuntimeError):
    """The Dr.Jit/Mitsuba back-end cannot be set up on this machine."""


def _llvm_major(path: str) -> int | None:
    match = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    return int(match.group(1)) if match else None


def find_libllvm(search_dirs=LLVM_SEARCH_DIRS) -> str | None:
    """Newest ``libLLVM`` shared object of version >= 16 in ``search_dirs``, or None."""
    found = []
    for folder in search_dirs:
        for path in glob.glob(os.path.join(folder, "libLLVM*.so*")) + glob.glob(
            os.path.join(folder, "libLLVM*.dylib")
        ):
            major = _llvm_major(path)
            if major is not None and major >= MIN_LLVM_MAJOR and os.path.isfile(path):
                found.append((major, path))
    return max(found)[1] if found else None


def configure_environment() -> None:
    """Set ``DRJIT_LIBLLVM_PATH`` and ``DRJIT_CACHE_DIR`` before Dr.Jit is imported."""
    if "drjit" not in sys.modules and not os.environ.get("DRJIT_LIBLLVM_PATH"):
        if sys.platform.startswith("linux") or sys.platform == "darwin":
            path = find_libllvm()
            if path is None:
                raise BackendError(INSTALL_HINT)
            os.environ["DRJIT_LIBLLVM_PATH"] = path
    cache = os.environ.setdefault(
        "DRJIT_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "ghum_dr", "drjit")
    )
    os.makedirs(cache, exist_ok=True)


configure_environment()

import drjit as dr  # noqa: E402  (must follow configure_environment)
import mitsuba as mi  # noqa: E402

_variant = None


def set_variant(variant: str | None = None) -> str:
    """Select the Mitsuba variant (``llvm_ad_rgb`` by default, ``cuda_ad_rgb`` on a GPU).

    Returns the variant in use. Raises :class:`BackendError` naming the variants that
    exist when the requested one is unavailable (e.g. ``cuda_ad_rgb`` without a GPU).
    """
    global _variant
    variant = variant or os.environ.get("GHUM_DR_VARIANT", DEFAULT_VARIANT)
    if variant == _variant:
        return variant
    if variant not in mi.variants():
        raise BackendError(f"Mitsuba variant {variant!r} is not available; have {mi.variants()}.")
    if variant.startswith("cuda") and not dr.has_backend(dr.JitBackend.CUDA):
        raise BackendError(f"Variant {variant!r} needs a CUDA GPU and driver; none was found.")
    mi.set_variant(variant)
    _variant = variant
    return variant


def variant() -> str:
    """The active variant, selecting the default one on first use."""
    return _variant or set_variant()


@contextlib.contextmanager
def deterministic():
    """Run Dr.Jit's kernels on one thread inside the block, for bit-reproducible results.

    With more threads, float scatter-add reductions (the gradient of every gather) sum in a
    different order on each run, and an optimisation amplifies those last bits: the same
    monocular fit differs by tens of millimetres from run to run. One thread costs little
    for small kernels (a keypoint-only fit: 9.7 vs 8.9 s) and up to 2x for renders.
    Usage: ``with ghum_dr.deterministic(): result = fit(model, targets)``."""
    previous = dr.thread_count()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.set_thread_count(previous)


def array_namespace():
    """Dr.Jit's AD array module matching the variant (``drjit.llvm.ad`` or ``drjit.cuda.ad``).

    The body model takes its array types from here when it is imported, so choose the
    variant first (``GHUM_DR_VARIANT=cuda_ad_rgb``) to run it on a GPU.
    """
    return dr.cuda.ad if variant().startswith("cuda") else dr.llvm.ad


set_variant()
