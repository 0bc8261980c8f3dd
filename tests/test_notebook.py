"""notebooks/cuer_walkthrough.ipynb executes top to bottom (nbclient), on small settings."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK = ROOT / "notebooks" / "cuer_walkthrough.ipynb"


# After the experiment runner's test (tests/test_experiment.py), on its worker: the notebook's
# smoke grid then loads the CUER cell's programs from the suite's compilation cache.
@pytest.mark.xdist_group("smoke_programs")
def test_walkthrough_notebook_executes(tmp_path: Path, monkeypatch) -> None:
    # The kernel inherits this environment: this checkout's package, outputs under tmp_path.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT),
                                                                    os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("CUER_NOTEBOOK_RUNS", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.output_type == "error"]
    assert not errors
    assert (tmp_path / "smoke" / "pointmass__cuer" / "replay_counters.npz").is_file()
    report = (tmp_path / "smoke_report" / "report.md").read_text()
    assert "### Probability of improvement" in report
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                      for o in c.get("outputs", []))
    assert "complete (skipped)" in printed  # the second experiment call trained nothing
