"""The numba settings shared by the compiled quality core (``wrenches``, ``pyramid_faces``,
``facet_search``, ``inner_hull``, ``lrw``).

No fastmath, so every result is IEEE arithmetic in the order written; the GIL is released, so the
quality service's other threads (queries, status) keep running while a grasp is scored. Small helpers are plain
kernels too: LLVM inlines them into their callers, and numba's own inlining (``inline="always"``)
was slower and made the first compile longer (docs/performance.md). Helpers that allocate
nothing are ``leaf`` kernels, without reference counting (see ``leaf``).

Compiled code is cached on first use, in a directory named after a hash of the core's sources (this
folder, not the service's) and the numba version. numba checks only a function's own file, while a compiled caller also
holds the code of what it calls and the constants it read (``tolerances.py``): a change to any
file here must recompile everything, never run stale code.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numba
from numba import njit

#: the folder whose sources make the cache key: the core alone, so editing the service recompiles nothing
SOURCES = Path(__file__).resolve().parent


def cache_dir(sources: Path, base: Path) -> Path:
    """``base/numba-<hash>``, the hash over the numba version and every ``*.py`` in ``sources``."""
    digest = hashlib.sha256(numba.__version__.encode())
    for path in sorted(sources.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return base / f"numba-{digest.hexdigest()[:16]}"


def _use_cache_dir(path: Path) -> None:
    """Point numba's cache at ``path``, removing the caches of earlier sources beside it; when that
    folder is not writable (a read-only install), at the same name under ~/.cache/graspq, so numba
    never falls back to its own per-file cache."""
    if not os.access(path.parent if path.parent.exists() else path.parent.parent, os.W_OK):
        path = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "graspq" / path.name
    if not path.exists():
        for old in path.parent.glob("numba-*"):
            shutil.rmtree(old, ignore_errors=True)
    numba.config.CACHE_DIR = str(path)  # type: ignore[attr-defined]  # NUMBA_CACHE_DIR, set late


_use_cache_dir(cache_dir(SOURCES, Path(os.environ.get("NUMBA_CACHE_DIR") or SOURCES / "__pycache__")))

kernel = njit(cache=True, error_model="numpy", nogil=True)
#: For helpers that allocate nothing: compiled without numba's reference counting (its private
#: ``_nrt`` option), so a call no longer increments and decrements every array argument with an
#: atomic instruction. Those were a visible part of the search's time, also after LLVM inlined
#: the helper (docs/performance.md).
#: A numba without the option fails on import, in every test, not silently.
leaf = njit(cache=True, error_model="numpy", nogil=True, _nrt=False)  # type: ignore[call-overload]
