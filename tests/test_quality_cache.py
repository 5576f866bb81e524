"""The compiled core's cache directory follows every source file of the package."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.quality.core.jit import cache_dir

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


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


def test_warm_up_compiles_every_path_the_service_takes() -> None:
    """In a fresh process, after warm_up(), scoring sets from moving joints and pose, a block of the
    uncertainty band and answering an evaluate request with measures compile nothing more (a path
    left out would stall the first sets of a service for a second or more)."""
    import subprocess
    import sys

    script = """
import numba, numpy as np, services.quality.core as package, pkgutil, importlib
from services.quality.warm_up import warm_up
warm_up()
modules = [importlib.import_module("services.quality.core." + m.name) for m in pkgutil.iter_modules(package.__path__)]
def signatures():
    return {(mod.__name__, name): len(obj.signatures) for mod in modules for name, obj in vars(mod).items()
            if isinstance(obj, numba.core.registry.CPUDispatcher)}
before = signatures()
from common.messages import Forces
from common.service import Service
from services.quality import evaluate
from services.quality.params import QualityParams
from services.quality.service import QualityConfig, QualityPipeline
config = QualityConfig(params=QualityParams().updated({"mu": 0.4}), max_rate=1000)
pipeline = QualityPipeline(Service("quality", config), config)
rng = np.random.default_rng(0)
q = np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11])
for k in range(4):
    pipeline.joints.add(k * 0.003, k, q + rng.normal(0, 1e-3, 16))
    pipeline.pose.add(k * 0.003, k, np.array([0.36, -0.05, 0.24, 1.0, 0, 0, 0]) + rng.normal(0, 1e-4, 7))
forces = {"index": [1.51, 0.66, 0.85], "middle": [1.71, -0.94, 0.82], "thumb": [-0.47, -0.33, 2.8]}
scored = [pipeline.process(Forces(0.001 + 0.003 * k, k, forces)) for k in range(3)]
assert all(m is not None and m["unit"]["force_closure"] for m in scored), scored
found = [{"position": c["position"], "force": c["force"]} for c in scored[-1]["contacts"]]
grasp = {"mu": 0.4, "edges": 6, "contacts": found}
evaluate({**grasp, "measures": ["sigma_min", "isotropy"]})
from services.quality.core.uncertainty import Draws, ErrorModel, band, grasp_of_arrays
block = grasp_of_arrays([c["position"] for c in found], [c["force"] for c in found], 0.4, 6, 1.0, np.zeros(3))
block.slots = np.array([0, 1, 3])  # as the pipeline gives them (a finger's row of the draws)
band(block, ErrorModel(), Draws().get(59, 4, 1, 1.0))  # the band's thread, as the service runs it
after = signatures()
assert len(before) > 10, before
new = {k: after[k] - before.get(k, 0) for k in after if after[k] != before.get(k, 0)}
assert not new, f"compiled after warm_up: {new}"
"""
    root = Path(__file__).resolve().parent.parent
    done = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
