"""The typed configuration schema (OmegaConf structured configs, composed by Hydra).

``configs/config.yaml`` picks one file from each group (``env``, ``algo``, ``sampler``) and
these dataclasses type-check the result: an unknown key or a wrong type is an error that names
the key. :func:`validate` then refuses sizes that cannot work, naming the key to change.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import MISSING as MISSING_FIELD
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

# A checkout's top-level configs/ (the one a user edits); in an installed wheel, the copy
# shipped inside the package.
_CHECKOUT_CONFIGS = Path(__file__).resolve().parent.parent / "configs"
CONFIG_DIR = (_CHECKOUT_CONFIGS if (_CHECKOUT_CONFIGS / "config.yaml").is_file()
              else Path(__file__).resolve().parent / "configs")


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the key and the fix."""


@dataclass
class EnvConfig:
    name: str = "pendulum"  # see cuer_jax.envs.make_env for the valid names
    num_envs: int = 1  # E: environments stepped per iteration
    episode_length: int | None = None  # time limit; None = the env's default
    # brax physics pipeline (mjx, generalized, positional, spring), or 'gymnasium' for the
    # host loop (the default for a Gymnasium id such as HalfCheetah-v4)
    backend: str | None = None
    # how finished JAX envs get fresh start states: pool | every_step | lazy (see
    # cuer_jax.envs.base.build_vec_env); every_step and lazy give the same numbers
    resets: str = "pool"


@dataclass
class AlgoConfig:
    name: str = "td3"  # td3 | sac
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])  # MLP widths
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the twin critics
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target networks
    policy_noise: float = 0.2  # TD3: std of the target policy smoothing noise
    noise_clip: float = 0.5  # TD3: clip of that noise
    policy_delay: int = 2  # TD3: critic updates per actor update
    exploration_noise: float = 0.1  # TD3: std of the acting noise
    alpha_lr: float = 3e-4  # SAC: learning rate of the temperature
    init_alpha: float = 1.0  # SAC: initial temperature
    target_entropy: float | None = None  # SAC; None = -action_dim


@dataclass
class SamplerConfig:
    name: str = "cuer"  # uniform | per | cuer
    cer: bool = False  # add the newest transition(s) to every batch (CER)
    cer_num_recent: int | None = None  # None = num_envs (the whole newest add)
    alpha: float = 0.6  # PER: priority exponent
    eps: float = 1e-6  # PER: added to |TD error|
    beta_start: float = 0.4  # PER: importance exponent, annealed to 1
    initial_quota: int | None = None  # CUER: quota K; None = batch_size * grad_steps / num_envs
    # when draws change the tree (PER, CUER): batch (after each batch, the papers' rule) |
    # iteration (all grad_steps batches of an iteration drawn from the tree at its start,
    # then the TD-error priorities / quota uses written at once)
    update_every: str = "batch"
    # tree sampling (PER, CUER)
    stratified: bool | None = None  # None = PER stratified, CUER plain (as the paper's code)
    arity: int = 8  # sum-tree fan-out
    # how the tree is read and written: auto (per backend) | jax | native (CPU) | pallas (GPU)
    tree_kernel: str = "auto"


@dataclass
class DistributedConfig:
    """Several processes (hosts) sharing one run: each runs a block of the seeds."""

    num_processes: int = 1  # 1 = a single process, nothing to coordinate
    process_id: int = 0  # this process, in [0, num_processes)
    # host:port of process 0 for jax.distributed.initialize; None = independent processes
    # (e.g. a SLURM array), "auto" = let JAX detect the cluster (SLURM, Open MPI, ...)
    coordinator_address: str | None = None


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    paper: dict | None = None  # set by configs/paper/*.yaml (a record of the protocol)
    seed: int = 0  # root seed (seed i of seeds gets its own split key)
    seeds: int = 1  # independent seeds run at once with jax.vmap
    devices: int | None = None  # local devices the seeds are sharded over; None = all that fit
    total_steps: int = 12_000  # env steps per seed, warm-up included
    warmup_steps: int = 2_000  # random-action steps before learning starts
    batch_size: int = 256  # B
    grad_steps: int = 1  # G: gradient steps per iteration (of E env steps)
    buffer_capacity: int = 100_000  # the paper configs use 1M
    eval_every: int = 2_000  # env steps between evaluations
    eval_episodes: int = 10  # deterministic episodes per evaluation, on separate envs
    log_every: int = 1_000  # env steps between metric rows (one jitted chunk)
    run_root: str = "runs"  # runs/{env}__{algo}__{sampler}__{time}/
    run_name: str | None = None  # override the generated directory name
    progress: bool = True  # progress bar on the terminal
    tensorboard: bool = True  # write TensorBoard events to RUN_DIR/tb/
    # env steps between checkpoints; None = eval_every; 0 = only at the end and on SIGINT/SIGTERM
    checkpoint_every: int | None = None
    keep_checkpoints: int = 3  # the newest N checkpoints are kept in RUN_DIR/checkpoints/
    resume: str | None = None  # a run directory to continue (python -m cuer_jax.train resume=DIR)


# TrainConfig's nested sections, by key.
_SECTIONS = {"env": EnvConfig, "algo": AlgoConfig, "sampler": SamplerConfig,
             "distributed": DistributedConfig}


def schema_lines() -> list[str]:
    """``  key = default  # meaning`` for every key of the schema, the meaning read from the
    comment beside (or the line above) its field in this file: one place documents a key."""
    import inspect

    def walk(cls: type, prefix: str) -> list[str]:
        source = inspect.getsource(cls).splitlines()
        out = []
        for f in fields(cls):
            sub = _SECTIONS.get(f.name) if cls is TrainConfig else None
            if sub is not None:
                out += walk(sub, f"{f.name}.")
                continue
            if f.name == "paper":
                continue  # set by the paper group, not by hand
            row = next(i for i, ln in enumerate(source) if ln.strip().startswith(f"{f.name}:"))
            meaning = source[row].partition("#")[2].strip()
            if not meaning:  # a comment block right above the field
                above = row
                while source[above - 1].strip().startswith("#"):
                    above -= 1
                meaning = " ".join(ln.strip().lstrip("# ") for ln in source[above:row])
            default = f.default_factory() if f.default_factory is not MISSING_FIELD else (
                f.default)
            out.append(f"  {prefix}{f.name} = {default}" + (f"  # {meaning}" if meaning else ""))
        return out

    return walk(TrainConfig, "")


_STORE_READY = False


def _register() -> None:
    global _STORE_READY
    if not _STORE_READY:
        store = ConfigStore.instance()
        store.store(name="train_schema", node=TrainConfig)
        store.store(group="env", name="env_schema", node=EnvConfig)
        store.store(group="algo", name="algo_schema", node=AlgoConfig)
        store.store(group="sampler", name="sampler_schema", node=SamplerConfig)
        _STORE_READY = True


def _valid_keys(full_key: str) -> list[str]:
    """Field names at the level of ``full_key`` in the schema (for suggestions)."""
    node: object = TrainConfig
    for part in full_key.split(".")[:-1]:
        hint = {f.name: f for f in fields(node)}.get(part) if is_dataclass(node) else None
        if hint is None:
            return []
        node = _SECTIONS.get(part)
    return [f.name for f in fields(node)] if is_dataclass(node) else []


def _clean_message(err: Exception) -> str:
    """One line naming the key: Hydra wraps OmegaConf's precise error in a vaguer one."""
    cause = err.__cause__ if isinstance(err.__cause__, OmegaConfBaseException) else err
    text = str(cause).strip()
    full_key = getattr(cause, "full_key", None)
    if isinstance(cause, (ConfigAttributeError, ConfigKeyError)) and full_key:
        valid = _valid_keys(full_key)
        near = difflib.get_close_matches(full_key.split(".")[-1], valid, n=1)
        hint = f" Did you mean '{near[0]}'?" if near else ""
        return (f"unknown config key '{full_key}'.{hint} Valid keys here: "
                f"{', '.join(valid)}")
    first = text.splitlines()[0] if text else type(cause).__name__
    if full_key:
        return f"bad value for config key '{full_key}': {first}"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()
             and "HYDRA_FULL_ERROR" not in ln and "_schema" not in ln]
    message = " ".join(lines).split("Config search path")[0].strip()
    message = message.replace("Available options", "valid choices")
    # A mistyped group option (sampler=cuerr): Hydra lists the choices; name the nearest.
    missing = re.search(r"Could not find '(\w+)/([^']+)' valid choices in '\w+': (.*)$", message)
    if missing:
        group, name, choices = missing.group(1), missing.group(2), missing.group(3).split()
        near = difflib.get_close_matches(name, choices, n=1)
        hint = f" Did you mean {group}={near[0]}?" if near else ""
        return (f"unknown {group} '{name}' (config group {group}=...).{hint} Valid choices: "
                f"{', '.join(choices)}")
    return message


def load(overrides: list[str] | None = None, config_dir: Path | None = None) -> TrainConfig:
    """Compose ``configs/config.yaml`` with ``key=value`` overrides into a typed config."""
    _register()
    config_dir = Path(config_dir or CONFIG_DIR)
    if not (config_dir / "config.yaml").exists():
        raise ConfigError(f"no config.yaml in {config_dir}: run from a checkout of cuer_jax "
                          "(pip install -e .) so that configs/ sits next to the package")
    try:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            cfg = compose(config_name="config", overrides=list(overrides or []))
        # Re-merge as a plain dict: a '+key=value' override must not slip past the schema.
        plain = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        typed = OmegaConf.merge(OmegaConf.structured(TrainConfig), plain)
        result = OmegaConf.to_object(typed)
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(_clean_message(err)) from None
    validate(result)
    return result


def load_over(base: str, overrides: list[str]) -> TrainConfig:
    """``overrides`` (plain ``key=value``) applied on a stored ``config.yaml`` text (resume).

    Config groups (``algo=sac``) cannot be switched here: the stored config is the reference.
    """
    try:
        stored = OmegaConf.merge(OmegaConf.structured(TrainConfig), OmegaConf.create(base))
    except OmegaConfBaseException as err:
        raise ConfigError(f"the stored config is not a valid cuer_jax config: "
                          f"{_clean_message(err)}") from None
    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep or key.startswith(("+", "~")):
            raise ConfigError(f"on resume, overrides must be plain key=value, got {item!r}")
        if key in ("env", "algo", "sampler", "paper"):
            raise ConfigError(f"cannot apply {item!r} on resume: config groups cannot be "
                              "switched; the run's stored config.yaml is the reference")
        try:
            stored = OmegaConf.merge(stored, OmegaConf.from_dotlist([item]))
        except OmegaConfBaseException as err:
            raise ConfigError(f"cannot apply {item!r} on resume: {_clean_message(err)}") from None
    result = OmegaConf.to_object(stored)
    validate(result)
    return result


def to_yaml(config: TrainConfig) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(config))


def as_dict(config: TrainConfig) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)


def from_dict(data: dict | DictConfig) -> TrainConfig:
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), data))


def validate(c: TrainConfig) -> None:
    """Refuse settings that cannot work. Each message names the key to change."""
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise ConfigError(message)

    need(c.algo.name in ("td3", "sac"), f"algo.name must be td3 or sac, got {c.algo.name!r}")
    a = c.algo
    need(len(a.hidden_sizes) >= 1 and all(h >= 1 for h in a.hidden_sizes),
         f"algo.hidden_sizes must list one or more layer widths >= 1, got {list(a.hidden_sizes)}")
    for key in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
        need(getattr(a, key) > 0, f"algo.{key} must be > 0, got {getattr(a, key)}")
    need(0 < a.gamma <= 1, f"algo.gamma must be in (0, 1], got {a.gamma}")
    need(0 < a.tau <= 1, f"algo.tau must be in (0, 1], got {a.tau}")
    need(a.policy_delay >= 1, f"algo.policy_delay must be >= 1, got {a.policy_delay}")
    for key in ("policy_noise", "noise_clip", "exploration_noise"):
        need(getattr(a, key) >= 0, f"algo.{key} must be >= 0, got {getattr(a, key)}")
    need(c.sampler.name in ("uniform", "per", "cuer"),
         f"sampler.name must be uniform, per or cuer, got {c.sampler.name!r}")
    for key in ("seeds", "total_steps", "batch_size", "grad_steps", "buffer_capacity",
                "eval_every", "eval_episodes", "log_every"):
        need(getattr(c, key) >= 1, f"{key} must be >= 1, got {getattr(c, key)}")
    need(c.env.num_envs >= 1, f"env.num_envs must be >= 1, got {c.env.num_envs}")
    need(c.warmup_steps >= 0, f"warmup_steps must be >= 0, got {c.warmup_steps}")
    e = c.env.num_envs
    need(c.buffer_capacity >= e,
         f"buffer_capacity ({c.buffer_capacity}) is smaller than env.num_envs ({e}): one "
         "iteration adds num_envs transitions; raise buffer_capacity")
    need(c.batch_size <= c.buffer_capacity,
         f"batch_size ({c.batch_size}) is larger than buffer_capacity ({c.buffer_capacity}): "
         "lower batch_size or raise buffer_capacity")
    need(c.batch_size <= max(c.warmup_steps, e),
         f"batch_size ({c.batch_size}) is larger than warmup_steps ({c.warmup_steps}): the "
         "first batch would be drawn from fewer transitions than it holds; raise warmup_steps "
         "or lower batch_size")
    need(c.total_steps > c.warmup_steps,
         f"total_steps ({c.total_steps}) must exceed warmup_steps ({c.warmup_steps})")
    need(c.log_every % e == 0,
         f"log_every ({c.log_every}) must be a multiple of env.num_envs ({e})")
    for key in ("warmup_steps", "total_steps", "eval_every"):
        # Every jitted chunk is log_every env steps: one compiled shape, no re-tracing.
        need(getattr(c, key) % c.log_every == 0,
             f"{key} ({getattr(c, key)}) must be a multiple of log_every ({c.log_every})")
    if c.checkpoint_every is not None:
        need(c.checkpoint_every >= 0 and c.checkpoint_every % c.log_every == 0,
             f"checkpoint_every ({c.checkpoint_every}) must be 0 (only at the end) or a "
             f"multiple of log_every ({c.log_every})")
    need(c.keep_checkpoints >= 1, f"keep_checkpoints must be >= 1, got {c.keep_checkpoints}")
    need(c.sampler.arity >= 2, f"sampler.arity must be >= 2, got {c.sampler.arity}")
    kernels = ("auto", "jax", "native", "pallas")  # sumtree.KERNELS (config imports no jax)
    need(c.sampler.tree_kernel in kernels,
         f"sampler.tree_kernel must be one of {kernels}, got {c.sampler.tree_kernel!r}")
    if c.sampler.tree_kernel == "pallas":
        need(c.sampler.arity & (c.sampler.arity - 1) == 0,
             f"sampler.tree_kernel=pallas needs a power-of-two sampler.arity, got "
             f"{c.sampler.arity}")
    d = c.distributed
    need(d.num_processes >= 1, f"distributed.num_processes must be >= 1, got {d.num_processes}")
    need(0 <= d.process_id < d.num_processes,
         f"distributed.process_id ({d.process_id}) must be in [0, distributed.num_processes="
         f"{d.num_processes})")
    need(c.seeds % d.num_processes == 0,
         f"seeds ({c.seeds}) do not divide over distributed.num_processes ({d.num_processes}): "
         "set seeds to a multiple of it")
    need(d.num_processes == 1 or c.run_name is not None,
         "several processes write one run directory: set run_name (the same on every process)")
    if c.sampler.cer_num_recent is not None:
        need(1 <= c.sampler.cer_num_recent <= c.batch_size,
             f"sampler.cer_num_recent must be in [1, batch_size={c.batch_size}]")
    if c.sampler.initial_quota is not None:
        need(c.sampler.initial_quota >= 1,
             f"sampler.initial_quota must be >= 1, got {c.sampler.initial_quota}")
    need(c.sampler.update_every in ("batch", "iteration"),
         f"sampler.update_every must be batch or iteration, got {c.sampler.update_every!r}")
    if c.sampler.update_every != "batch":
        need(c.sampler.name in ("per", "cuer"),
             f"sampler.update_every={c.sampler.update_every} is a PER / CUER setting; "
             f"sampler.name is {c.sampler.name}: drop it or pick per or cuer")
        need(not c.sampler.cer,
             "sampler.update_every=iteration with sampler.cer=true is not built (CER draws "
             "its batches one after another): use update_every=batch with CER")
    from cuer_jax.envs import RESET_MODES

    need(c.env.resets in RESET_MODES,
         f"env.resets must be one of {', '.join(RESET_MODES)}, got {c.env.resets!r}")
    _validate_gym_env(c.env)
    from cuer_jax.envs import check_env, uses_host_loop

    if not uses_host_loop(c.env.name, c.env.backend):
        try:  # before anything is built or written
            check_env(c.env.name, c.env.backend)
        except ValueError as err:
            raise ConfigError(f"env: {err} (config keys env.name, env.backend)") from None


def _validate_gym_env(env: EnvConfig) -> None:
    """A Gymnasium id must be one the host loop knows, with its extra installed; the JAX
    envs' settings are left at their defaults."""
    from cuer_jax.envs import uses_host_loop

    if uses_host_loop(env.name, env.backend):
        from cuer_jax.envs.gym_env import GymEnvError, check_env_id

        if env.resets != EnvConfig.resets:
            raise ConfigError(f"env.resets={env.resets} is a setting of the JAX envs; "
                              "Gymnasium envs reset in the host loop (autoreset SAME_STEP, "
                              "fresh seeds): drop it")

        try:
            check_env_id(env.name)
        except GymEnvError as err:
            raise ConfigError(f"env.name: {err}") from None
