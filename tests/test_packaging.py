"""A built wheel carries everything a run needs outside a checkout: the configs (under
cuer_jax/configs) and the CPU kernels' C++ source."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_wheel_ships_the_configs(tmp_path: Path) -> None:
    # Built from a copy: pip builds in the source tree and would leave build/ in the checkout.
    source = tmp_path / "src"
    for name in ("cuer_jax", "configs"):
        shutil.copytree(ROOT / name, source / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                           str(tmp_path), str(source)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("cuer_jax-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"cuer_jax/configs/{p.relative_to(ROOT / 'configs')}"
               for p in (ROOT / "configs").rglob("*.yaml")}
    assert shipped and shipped <= names, sorted(shipped - names)[:5]
    assert "cuer_jax/replay/native/sumtree_cpu.cc" in names
    modules = {str(p.relative_to(ROOT)) for p in (ROOT / "cuer_jax").rglob("*.py")}
    assert modules <= names, sorted(modules - names)[:5]  # every subpackage is listed
