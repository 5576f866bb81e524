"""The compiled core's cache directory follows every source file of the package."""

from __future__ import annotations

from pathlib import Path

from services.quality.jit import cache_dir


def test_cache_dir_changes_with_any_source_and_only_with_sources(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "search.py").write_text("A = 1\n")
    (src / "tolerances.py").write_text("VALID_REL = 1e-7\n")
    base = tmp_path / "cache"
    first = cache_dir(src, base)
    assert first.parent == base and first.name.startswith("numba-")
    assert cache_dir(src, base) == first
    (src / "notes.md").write_text("not a source")
    assert cache_dir(src, base) == first
    (src / "tolerances.py").write_text("VALID_REL = 1e-8\n")  # a constant a caller compiled in
    second = cache_dir(src, base)
    assert second != first
    (src / "extra.py").write_text("")
    assert cache_dir(src, base) not in (first, second)
