"""Every config error gives one message naming the key; the CLI prints it without a traceback."""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
import re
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
    """Each loads with the thesis's networks; its 1M-slot buffers are checkpointed every 100k
    steps, not at every evaluation; the Gymnasium tasks evaluate the thesis's five episodes."""
    c = C.load([f"paper={paper}"])
    assert c.algo.name == paper.split("_")[0] and c.algo.hidden_sizes == [256, 256]
    assert c.buffer_capacity == 1_000_000 and c.checkpoint_every == 100_000
    if paper.endswith(("_v4", "_v3")):
        assert c.eval_episodes == 5 and c.eval_every == 5_000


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
    # issue 46: non-finite numbers, sizes that are not positive (a JAX and a Gymnasium env),
    # values that could only fail later, empty names
    (["algo.critic_lr=inf"], "config error: algo.critic_lr must be a finite number, got inf"),
    (["algo=sac", "algo.target_entropy=nan"],
     "config error: algo.target_entropy must be a finite number, got nan"),
    (["env.episode_length=0"], "config error: env.episode_length must be >= 1, got 0"),
    (["env=pendulum_v1", "env.episode_length=0"],
     "config error: env.episode_length must be >= 1, got 0"),
    (["total_steps=3000000000"], "config error: total_steps must be at most 2147483647"),
    (["seed=4294967296"], "config error: seed must be in [0, 4294967295] (jax.random.PRNGKey "
                          "keeps 32 bits), got 4294967296"),
    (["buffer_capacity=20000000"], "config error: sampler: capacity x initial_quota = "
                                   "20000000 x 256 = 5120000000 can overflow the int32 quota"),
    (["wandb=true", "wandb_project=a/b"],
     "config error: W&B refuses wandb_project: Invalid project name 'a/b'"),
    (["run_name="], "config error: run_name must name a directory, got ''"),
])
def test_refused_before_a_run_directory_exists(tmp_path: Path, capsys, overrides: list[str],
                                                message: str) -> None:
    from cuer_jax import train as T

    assert T.main([*overrides, f"run_root={tmp_path}", "progress=false"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())  # no run directory was made


def test_a_state_larger_than_the_device_is_refused_naming_its_sizes(tmp_path: Path,
                                                                   capsys) -> None:
    """Replay buffers past the machine's memory (here 1.5 TB, 16 lanes x 2e9 slots): one line
    with the sizes and the keys to change, before anything is allocated or written."""
    from cuer_jax import train as T

    assert T.main(["sampler=uniform", "seeds=16", "buffer_capacity=2000000000",
                   f"run_root={tmp_path}", "progress=false"]) == 2
    err = capsys.readouterr().err
    found = re.fullmatch(r"config error: the train state needs ([\d.]+) GB per device but "
                         r"cpu:0 has ([\d.]+) GB: its replay buffers are ([\d.]+) GB \(16 "
                         r"lanes x 2,000,000,000 slots x (\d+) bytes\)\. Lower "
                         r"buffer_capacity .*\(devices\)\n", err)
    assert found, err
    need, have, buffers, slot = map(float, found.groups())
    assert need > have and need >= buffers == round(16 * 2e9 * slot / 1e9, 1)
    assert not any(tmp_path.iterdir())


# --- every key of the schema: non-finite floats and sizes that are not positive ---------------

def _schema_keys(kind: str) -> list[tuple[str, str]]:
    """``(group override or "", dotted key)`` of every ``float`` (``kind="float"``) or ``int``
    key of the schema (``X | None`` too): TrainConfig's, its sections' and every registered
    agent's and sampler's (keys several components share, once)."""
    pattern = re.compile(rf"{kind}( \| None)?")
    out, seen = [], set()

    def walk(cls: type, prefix: str, group: str) -> None:
        for f in dataclasses.fields(cls):
            key = f"{prefix}{f.name}"
            if f.name in C._SECTIONS and not prefix:
                walk(C._SECTIONS[f.name], f"{f.name}.", group)
            elif pattern.fullmatch(str(f.type)) and key not in seen:
                seen.add(key)
                out.append((group, key))

    walk(C.TrainConfig, "", "")
    for section in C._COMPONENTS:
        for name, cls in C._components(section).items():
            walk(cls, f"{section}.", f"{section}={name}")
    return out


@functools.cache
def _loaded(group: str) -> C.TrainConfig:
    return C.load([group] if group else [])


def _with(group: str, key: str, value: object) -> C.TrainConfig:
    """The config of ``group`` (a component choice) with ``key`` set to ``value``, unchecked."""
    config = copy.deepcopy(_loaded(group))
    *parents, last = key.split(".")
    node = config
    for part in parents:
        node = getattr(node, part)
    setattr(node, last, value)
    return config


FLOAT_KEYS = _schema_keys("float")
INT_KEYS = _schema_keys("int")


def test_the_schema_walk_finds_the_keys() -> None:
    assert {"algo.actor_lr", "algo.target_entropy", "sampler.eps", "sampler.beta_start"} <= {
        k for _, k in FLOAT_KEYS}
    assert {"seeds", "devices", "env.episode_length", "distributed.process_id",
            "sampler.initial_quota", "algo.policy_delay"} <= {k for _, k in INT_KEYS}


@pytest.mark.parametrize("group,key", FLOAT_KEYS, ids=[k for _, k in FLOAT_KEYS])
def test_every_float_key_refuses_non_finite_numbers(group: str, key: str) -> None:
    """Checked over the schema, not key by key: a float key added later is covered too."""
    for value in (math.inf, -math.inf, math.nan):
        with pytest.raises(C.ConfigError) as info:
            C.validate(_with(group, key, value))
        assert str(info.value) == f"{key} must be a finite number, got {value}"


@pytest.mark.parametrize("group,key", INT_KEYS, ids=[k for _, k in INT_KEYS])
def test_every_int_key_refuses_sizes_out_of_range(group: str, key: str) -> None:
    """A count or size below 1 (below 0 where 0 means something), or past int32 (the seed:
    past 32 bits), whatever the key; the message names it."""
    low = -1 if key in C.MAY_BE_ZERO else 0
    high = C.SEED_MAX + 1 if key == "seed" else C.INT32_MAX + 1
    for value in (low, high):
        with pytest.raises(C.ConfigError) as info:
            C.validate(_with(group, key, value))
        assert str(info.value).startswith(key) and "\n" not in str(info.value), info.value


@pytest.mark.parametrize("args,message", [
    (["resume="], "resume= needs a run directory"),
    (["resume=runs/a", "resume=runs/b"], "resume= is given 2 times (runs/a, runs/b)"),
    (["resume=runs/a", "run_name=b"], "run_name= has no effect with resume=: the run continues "
                                      "in runs/a; drop run_name="),
    (["resume=runs/a", "run_root=elsewhere"], "run_root= has no effect with resume="),
])
def test_resume_refuses_keys_it_would_ignore(tmp_path: Path, capsys, monkeypatch,
                                             args: list[str], message: str) -> None:
    from cuer_jax import train as T

    monkeypatch.chdir(tmp_path)
    assert T.main([*args, "progress=false"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"config error: {message}") and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())
