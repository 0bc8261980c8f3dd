"""Importing the library changes no global XLA flag; the commands set theirs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cuer_jax import xla_flags

ROOT = Path(__file__).resolve().parent.parent


def test_importing_the_library_leaves_xla_flags_alone() -> None:
    modules = "cuer_jax, cuer_jax.replay, cuer_jax.loop, cuer_jax.host_loop, cuer_jax.train"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", f"import os, {modules}; print(os.environ.get('XLA_FLAGS'))"],
        env={**env, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "None"


def test_apply_adds_the_missing_flags_and_keeps_the_users(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=xla_none")
    xla_flags.apply()
    value = os.environ["XLA_FLAGS"]
    assert value.startswith("--xla_backend_extra_options=xla_none ")
    assert "xla_cpu_disable_loop_unrolling" not in value  # the user's own stays
    assert "--xla_cpu_experimental_ynn_fusion_type=" in value
    xla_flags.apply()
    assert os.environ["XLA_FLAGS"] == value  # once only
    monkeypatch.delenv("XLA_FLAGS")
    xla_flags.apply()
    assert set(os.environ["XLA_FLAGS"].split()) == {f"--{k}={v}" for k, v in
                                                    xla_flags.flags().items()}
