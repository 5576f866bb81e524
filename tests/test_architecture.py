"""The layers hold (docs/architecture.md): the quality core is a library of its own, the world
simulator uses only that core of the quality folder, and the core's compile cache follows the core alone."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

from services.quality.core import jit

ROOT = Path(__file__).resolve().parent.parent
CORE = ROOT / "services" / "quality" / "core"
#: what the core may import besides the standard library and itself
CORE_MAY_IMPORT = (
    "numpy",
    "scipy",
    "numba",
    "common.errors",
    "common.geometry",
    "common.kinematics",
    "common.messages",
)


def imports_of(path: Path) -> set[str]:
    """Every module that ``path`` imports, relative imports made absolute."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names if module.startswith(("services", "common")))
    return found


def allowed_in_core(module: str) -> bool:
    top = module.split(".")[0]
    if module.startswith("services.quality.core") or module == "__future__":
        return True
    if any(module == m or module.startswith(m + ".") for m in CORE_MAY_IMPORT):
        return True
    return top in sys.stdlib_module_names


def test_the_core_imports_only_numpy_scipy_numba_and_common_geometry() -> None:
    wrong = {
        f"{path.name}: {module}"
        for path in sorted(CORE.glob("*.py"))
        for module in imports_of(path)
        if not allowed_in_core(module)
    }
    assert not wrong, wrong


def test_the_world_uses_only_the_core_of_the_quality_folder() -> None:
    wrong = {
        f"{path.name}: {module}"
        for path in sorted((ROOT / "services" / "world").glob("*.py"))
        for module in imports_of(path)
        if module.startswith("services.quality") and not module.startswith("services.quality.core")
    }
    assert not wrong, wrong


def test_importing_the_core_loads_no_zenoh_and_no_service() -> None:
    """At run time too: the package's own ``__init__`` is imported on the way to the core."""
    script = (
        "import sys, services.quality.core, services.quality;"
        "bad = [m for m in sys.modules if m == 'zenoh' or m.startswith('zenoh.') or m in"
        " ('services.quality.service', 'services.quality.config', 'common.service')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]


def test_the_compile_cache_key_covers_the_core_and_not_the_service(tmp_path: Path) -> None:
    """Editing a service file keeps the numba cache; editing a core file makes a new one."""
    assert jit.SOURCES == CORE
    copy = tmp_path / "quality"
    shutil.copytree(ROOT / "services" / "quality", copy, ignore=shutil.ignore_patterns("__pycache__"))
    base = tmp_path / "cache"
    key = jit.cache_dir(copy / jit.SOURCES.name, base)
    assert key == jit.cache_dir(CORE, base)  # the copy is the same sources
    with (copy / "service.py").open("a") as f:
        f.write("\n# a service edit\n")
    assert jit.cache_dir(copy / "core", base) == key
    with (copy / "core" / "lrw.py").open("a") as f:
        f.write("\n# a core edit\n")
    assert jit.cache_dir(copy / "core", base) != key
