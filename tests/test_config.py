"""Every config error gives one message naming the key; the CLI prints it without a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cuer_jax import config as C
from cuer_jax.loop import make_train

ROOT = Path(__file__).resolve().parent.parent


def test_default_config_is_td3_cuer_pendulum() -> None:
    c = C.load([])
    assert (c.algo.name, c.sampler.name, c.env.name) == ("td3", "cuer", "pendulum")


def test_groups_and_overrides_compose() -> None:
    c = C.load(["algo=sac", "sampler=per_cer", "env=hopper", "seeds=6", "total_steps=100000",
                "env.backend=positional"])
    assert c.algo.name == "sac" and c.sampler.name == "per" and c.sampler.cer
    assert c.env.name == "hopper" and c.env.backend == "positional" and c.seeds == 6
    paper = C.load(["paper=td3_walker2d"])
    assert paper.env.name == "walker2d" and paper.warmup_steps == 25_000
    assert paper.eval_every == 5_000 and paper.batch_size == 256


@pytest.mark.parametrize("paper", sorted(p.stem for p in (ROOT / "configs/paper").glob("*.yaml")))
def test_every_paper_config_loads(paper: str) -> None:
    c = C.load([f"paper={paper}"])
    assert c.algo.name == paper.split("_")[0] and c.algo.hidden_sizes == [256, 256]


@pytest.mark.parametrize("overrides,message", [
    (["foo=1"], "unknown config key 'foo'"),
    (["+foo=1"], "unknown config key 'foo'"),
    (["sampler=per", "sampler.alphax=1"],
     "unknown config key 'sampler.alphax'. Did you mean 'alpha'?"),
    (["sampler.initial_quotaa=1"],
     "unknown config key 'sampler.initial_quotaa'. Did you mean 'initial_quota'?"),
    (["sampler.alpha=0.5"], "unknown config key 'sampler.alpha'."),
    (["sampler.name=foo"], "sampler.name must be one of cuer, per, uniform, got 'foo'"),
    (["seeds=abc"], "bad value for config key 'seeds'"),
    (["algo.policy_delay=1.5"], "bad value for config key 'algo.policy_delay'"),
    (["algo=ppo"], "unknown algo 'ppo' (config group algo=...). Valid choices: sac, td3"),
    (["algo=td4"], "unknown algo 'td4' (config group algo=...). Did you mean algo=td3?"),
    (["sampler=cuerr"], "unknown sampler 'cuerr' (config group sampler=...). Did you mean "
                        "sampler=cuer? Valid choices: cuer, cuer_cer, per, per_cer, uniform"),
    (["algo.hidden_sizes=[0,64]"],
     "algo.hidden_sizes must list one or more layer widths >= 1, got [0, 64]"),
    (["algo.hidden_sizes=[]"], "algo.hidden_sizes must list one or more layer widths >= 1"),
    (["algo.actor_lr=-1"], "algo.actor_lr must be > 0, got -1.0"),
    (["algo.gamma=1.5"], "algo.gamma must be in (0, 1], got 1.5"),
    (["algo.tau=0"], "algo.tau must be in (0, 1], got 0.0"),
    (["algo.policy_delay=0"], "algo.policy_delay must be >= 1, got 0"),
    (["algo.exploration_noise=-0.1"], "algo.exploration_noise must be >= 0, got -0.1"),
    (["batch_size=5000"], "batch_size (5000) is larger than warmup_steps (2000)"),
    (["buffer_capacity=0"], "buffer_capacity must be >= 1"),
    (["env.num_envs=8", "buffer_capacity=4", "batch_size=2"],
     "buffer_capacity (4) is smaller than env.num_envs (8)"),
    (["buffer_capacity=100"], "batch_size (256) is larger than buffer_capacity (100)"),
    (["total_steps=2000"], "total_steps (2000) must exceed warmup_steps (2000)"),
    (["log_every=300"], "warmup_steps (2000) must be a multiple of log_every (300)"),
    (["seeds=0"], "seeds must be >= 1"),
    (["sampler.tree_kernel=triton"], "sampler.tree_kernel must be one of"),
    (["sampler.tree_kernel=pallas", "sampler.arity=6"],
     "sampler.tree_kernel=pallas needs a power-of-two sampler.arity, got 6"),
    (["sampler.update_every=epoch"], "sampler.update_every must be batch or iteration"),
    (["sampler=uniform", "sampler.update_every=iteration"],
     "sampler.update_every=iteration is a PER / CUER setting; sampler.name is uniform"),
    (["sampler=cuer_cer", "sampler.update_every=iteration"],
     "sampler.update_every=iteration with sampler.cer=true is not built"),
])
def test_config_errors_name_the_key(overrides: list[str], message: str) -> None:
    with pytest.raises(C.ConfigError) as info:
        C.load(overrides)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_errors_found_when_building_name_the_key() -> None:
    with pytest.raises(C.ConfigError, match="env: .*unknown env.*env.name"):
        make_train(C.load(["env.name=pong"]))
    with pytest.raises(C.ConfigError, match="overflow.*sampler.initial_quota"):
        make_train(C.load(["buffer_capacity=20000000", "warmup_steps=2000"]))


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "cuer_jax.train", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_cli_prints_one_line_and_no_traceback(tmp_path: Path) -> None:
    result = _cli("sampler.alphax=1", cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("config error: unknown config key")


def test_unwritable_output_dir_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the run root should be")
    result = _cli(f"run_root={blocker}", "total_steps=3000", cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "cannot write the run directory" in result.stderr and "run_root" in result.stderr


def test_sampler_labels_tell_the_update_rules_apart() -> None:
    from cuer_jax.results import sampler_label

    assert sampler_label(C.load(["sampler=cuer_cer"])) == "cuer+cer"
    assert sampler_label(C.load(["sampler=per", "sampler.update_every=iteration"])) == \
        "per@iteration"


def test_help_lists_groups_choices_and_keys(capsys) -> None:
    from cuer_jax import train as T

    assert T.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "  sampler: cuer, cuer_cer, per, per_cer, uniform, uniform_cer" in out
    assert "  algo: sac, td3" in out
    assert "  sampler.initial_quota = None  # CUER: quota K;" in out
    assert "  batch_size = 256  # B" in out
    keys = [ln.split(" = ")[0].strip() for ln in out.splitlines() if " = " in ln]
    for key in ("env.resets", "algo.hidden_sizes", "warmup_steps", "buffer_capacity", "seed",
                "checkpoint_every", "distributed.coordinator_address"):
        assert key in keys, key
    assert all("#" in ln for ln in out.splitlines() if ln.startswith("  ") and " = " in ln)


def test_cfg_job_prints_the_composed_config(capsys) -> None:
    from omegaconf import OmegaConf

    from cuer_jax import train as T

    assert T.main(["--cfg", "job", "sampler=per", "seeds=3"]) == 0
    printed = C.from_dict(OmegaConf.create(capsys.readouterr().out))
    assert printed == C.load(["sampler=per", "seeds=3"])
    assert T.main(["--cfg", "hydra"]) == 2
    assert capsys.readouterr().err == ("config error: only --cfg job is supported (prints the "
                                       "composed config)\n")
    assert T.main(["--cfg", "job", "sampler=cuerr"]) == 2
    assert "Did you mean sampler=cuer?" in capsys.readouterr().err


@pytest.mark.parametrize("overrides,message", [
    (["env.name=pong"], "config error: env: unknown env 'pong'; valid: pendulum"),
    (["env.backend=warp"], "config error: env: unknown backend 'warp' for env 'pendulum'"),
    (["env=hopper", "env.backend=warp"],
     "config error: env: unknown backend 'warp' for brax env 'hopper'"),
    (["seeds=2", "devices=2"], "config error: devices=2 but only 1 cpu device(s) are visible"),
    (["sampler.tree_kernel=pallas"], "config error: sampler.tree_kernel=pallas needs a GPU, "
                                     "and JAX runs on cpu here"),
])
def test_refused_before_a_run_directory_exists(tmp_path: Path, capsys, overrides: list[str],
                                                message: str) -> None:
    from cuer_jax import train as T

    assert T.main([*overrides, f"run_root={tmp_path}", "progress=false"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())  # no run directory was made
