"""The typed configuration schema (OmegaConf structured configs, composed by Hydra).

``configs/config.yaml`` picks one file from each group (``env``, ``algo``, ``sampler``) and
these dataclasses type-check the result: an unknown key or a wrong type is an error that names
the key. The ``algo`` and ``sampler`` sections are typed by the config dataclass of the agent
or sampler their ``name`` picks (``cuer_jax.registry``: each component owns its schema and
its checks). :func:`validate` then refuses sizes that cannot work, naming the key to change.
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import MISSING as MISSING_FIELD
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from cuer_jax import sweep
from cuer_jax.errors import ConfigError

# A checkout's top-level configs/ (the one a user edits); in an installed wheel, the copy
# shipped inside the package.
_CHECKOUT_CONFIGS = Path(__file__).resolve().parent.parent / "configs"
CONFIG_DIR = (_CHECKOUT_CONFIGS if (_CHECKOUT_CONFIGS / "config.yaml").is_file()
              else Path(__file__).resolve().parent / "configs")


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
    # Gymnasium host loop: worker processes stepping the sub-envs in parallel (0 = in this
    # process; None = one per sub-env up to the CPUs less 2, or 0 where that is fewer than 2;
    # cuer_jax.envs.env_pool)
    host_workers: int | None = None
    # Gymnasium host loop: how many of those workers hold only the evaluation envs, so that an
    # evaluation runs there while training goes on (its rows are written a chunk later; the
    # same numbers either way). None: the workers the train envs leave idle (as many train
    # envs per worker on fewer workers); 0: none, training waits for each evaluation
    host_eval_workers: int | None = None
    # Gymnasium host loop: each step's env output and action pass through pinned host memory,
    # moved by the jitted step itself (for a GPU's copies); the same numbers either way.
    # None (the default) or False: off, since jax 0.11.2 has aborted a long GPU run with it
    # (docs/gymnasium.md)
    host_pinned: bool | None = None
    # Gymnasium host loop: whether an iteration's gradient steps run on the device while the
    # envs step the next action: off (the action waits for them, the jitted loop's order) |
    # exact (only where they leave the policy as it is: TD3's critic-only steps; the same
    # trajectory) | lagged (always: the action comes from the parameters before the
    # iteration's steps, one update behind) | auto (exact where the run's device is not the
    # CPU, else off: the same numbers either way)
    host_overlap: str = "auto"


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
    # The agent's and the sampler's own config dataclasses (TD3Config, CUERConfig, ...),
    # chosen by their name when a config is loaded (see _typed).
    algo: Any = None
    sampler: Any = None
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
    # also log the metrics to Weights & Biases: one W&B run per seed, its files in RUN_DIR/wandb/
    # (needs pip install -e '.[wandb]')
    wandb: bool = False
    wandb_project: str = "cuer_jax"  # the W&B project
    wandb_entity: str | None = None  # the W&B team or user; None = your default entity
    wandb_group: str | None = None  # the W&B group; None = the run directory's name
    # offline: write RUN_DIR/wandb/ only (upload later: wandb sync RUN_DIR/wandb); online: stream
    # to the W&B server as well (needs wandb login)
    wandb_mode: str = "offline"
    wandb_tags: list[str] = field(default_factory=list)  # tags of the W&B runs
    # env steps between checkpoints; None = eval_every; 0 = only at the end and on SIGINT/SIGTERM
    checkpoint_every: int | None = None
    keep_checkpoints: int = 3  # the newest N checkpoints are kept in RUN_DIR/checkpoints/
    resume: str | None = None  # a run directory to continue (python -m cuer_jax.train resume=DIR)
    # numeric settings run as lanes of one program beside the seeds, e.g.
    # sweep.sampler.initial_quota=[64,256] (several keys: every combination; cuer_jax.sweep)
    sweep: dict = field(default_factory=dict)


# TrainConfig's nested sections of a fixed schema, by key (algo, sampler: see _components).
_SECTIONS = {"env": EnvConfig, "distributed": DistributedConfig}
# The component sections: the registry's lookup by name, and the name when none is given.
_COMPONENTS = {"algo": ("agent", "td3"), "sampler": ("sampler", "cuer")}


def _components(section: str) -> dict[str, type]:
    """Name -> config dataclass of every registered agent (``algo``) or sampler."""
    from cuer_jax import registry

    kind, default = _COMPONENTS[section]
    table = registry.agents() if kind == "agent" else registry.samplers()
    # The default component first: its defaults are the ones --help shows.
    return {name: table[name].config for name in sorted(table, key=lambda n: (n != default, n))}


def _component_config(section: str, name: str | None) -> type:
    from cuer_jax import registry

    kind, default = _COMPONENTS[section]
    try:
        return getattr(registry, kind)(default if name is None else name).config
    except registry.UnknownComponent as err:
        raise ConfigError(str(err)) from None


def _typed(data: Any) -> DictConfig:
    """``data`` (a dict or DictConfig of a whole config) merged onto the schema whose
    ``algo`` and ``sampler`` sections are the config dataclasses their names pick."""
    data = data if isinstance(data, DictConfig) else OmegaConf.create(data)
    sections = {key: _component_config(key, OmegaConf.select(data, f"{key}.name"))
                for key in _COMPONENTS}
    schema = OmegaConf.structured(TrainConfig(**{k: cls() for k, cls in sections.items()}))
    return OmegaConf.merge(schema, data)


def schema_lines() -> list[str]:
    """``  key = default  # meaning`` for every key of the schema, the meaning read from the
    comment beside (or the line above) its field where it is declared: one place documents a
    key. The ``algo`` and ``sampler`` keys are those of every registered agent and sampler."""
    import inspect

    def declared_in(cls: type, name: str) -> type:
        return next(c for c in reversed(cls.__mro__) if name in c.__dict__.get(
            "__annotations__", {}))

    def line(cls: type, f, prefix: str) -> str:
        source = inspect.getsource(declared_in(cls, f.name)).splitlines()
        row = next(i for i, ln in enumerate(source) if ln.strip().startswith(f"{f.name}:"))
        meaning = source[row].partition("#")[2].strip()
        if not meaning:  # a comment block right above the field
            above = row
            while source[above - 1].strip().startswith("#"):
                above -= 1
            meaning = " ".join(ln.strip().lstrip("# ") for ln in source[above:row])
        default = f.default_factory() if f.default_factory is not MISSING_FIELD else f.default
        return f"  {prefix}{f.name} = {default}" + (f"  # {meaning}" if meaning else "")

    out = []
    for f in fields(TrainConfig):
        if f.name in _COMPONENTS:
            seen: set[str] = set()
            for cls in _components(f.name).values():
                for g in fields(cls):
                    if g.name not in seen:
                        seen.add(g.name)
                        out.append(line(cls, g, f"{f.name}."))
        elif f.name in _SECTIONS:
            out += [line(_SECTIONS[f.name], g, f"{f.name}.") for g in fields(_SECTIONS[f.name])]
        elif f.name != "paper":  # set by the paper group, not by hand
            out.append(line(TrainConfig, f, ""))
    return out


_STORED: set[tuple[str, str]] = set()  # (group, component) already in Hydra's ConfigStore


def _register(config_dir: Path = CONFIG_DIR) -> None:
    """The schemas into Hydra's ConfigStore, including components registered since."""
    store = ConfigStore.instance()
    if not _STORED:
        store.store(name="train_schema", node=TrainConfig)
        store.store(group="env", name="env_schema", node=EnvConfig)
        _STORED.add(("", ""))
    for section in _COMPONENTS:
        for name, cls in _components(section).items():
            if (section, name) in _STORED:
                continue
            # configs/<section>/<name>.yaml starts from <name>_schema; a component without
            # a YAML is an option of the group as it is (its dataclass defaults).
            store.store(group=section, name=f"{name}_schema", node=cls)
            if not (config_dir / section / f"{name}.yaml").exists():
                store.store(group=section, name=name, node=cls)
            _STORED.add((section, name))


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
        # The node's own dataclass (an agent's or sampler's section) knows its keys.
        node_type = getattr(cause, "object_type", None)
        valid = ([f.name for f in fields(node_type)] if is_dataclass(node_type)
                 else _valid_keys(full_key))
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
    config_dir = Path(config_dir or CONFIG_DIR)
    _register(config_dir)
    if not (config_dir / "config.yaml").exists():
        raise ConfigError(f"no config.yaml in {config_dir}: run from a checkout of cuer_jax "
                          "(pip install -e .) so that configs/ sits next to the package")
    overrides = list(overrides or [])
    # sweep.KEY=[...] names keys of other sections, which Hydra's struct mode would refuse
    # as new keys under `sweep`: merged after composing (cuer_jax.sweep checks them).
    sweeps = [o for o in overrides if o.startswith("sweep.")]
    try:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            cfg = compose(config_name="config",
                          overrides=[o for o in overrides if o not in sweeps])
        # Re-merge as a plain dict: a '+key=value' override must not slip past the schema.
        plain = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        if sweeps:
            plain = OmegaConf.merge(plain, OmegaConf.from_dotlist(sweeps))
        result = OmegaConf.to_object(_typed(plain))
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(_clean_message(err)) from None
    validate(result)
    check_wandb(result)
    return result


def load_over(base: str, overrides: list[str]) -> TrainConfig:
    """``overrides`` (plain ``key=value``) applied on a stored ``config.yaml`` text (resume).

    Config groups (``algo=sac``) cannot be switched here: the stored config is the reference.
    """
    try:
        stored = _typed(upgrade(OmegaConf.to_container(OmegaConf.create(base))))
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


def yaml_file(directory: Path, name: str) -> Path | None:
    """``directory/{name}.yaml``, or ``name`` itself when it is a path to a ``.yaml`` file;
    None when neither exists."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    candidate = directory / f"{name}.yaml"
    return candidate if candidate.is_file() else None


def to_yaml(config: TrainConfig) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(config))


def as_dict(config: TrainConfig) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)


def from_dict(data: dict | DictConfig) -> TrainConfig:
    return OmegaConf.to_object(_typed(data))


# Keys every sampler / agent section had when one schema held them all. A stored config
# (config.yaml, a checkpoint's record) of that layout carries them for every component,
# where those the component does not have changed nothing.
_SHARED_KEYS_BEFORE = {
    "sampler": {"cer", "cer_num_recent", "alpha", "eps", "beta_start", "initial_quota",
                "update_every", "stratified", "arity", "tree_kernel"},
    "algo": {"policy_noise", "noise_clip", "policy_delay", "exploration_noise", "alpha_lr",
             "init_alpha", "target_entropy"},
}


def upgrade(data: dict) -> dict:
    """A stored config of the one-schema layout in today's: the ``algo`` / ``sampler`` keys
    of that layout the named component lacks are dropped (they had no effect on it), and
    ``sampler.stratified: null`` meant the sampler's own default."""
    data = dict(data)
    for section, before in _SHARED_KEYS_BEFORE.items():
        part = data.get(section)
        if not isinstance(part, dict):
            continue
        try:
            own = {f.name: f for f in fields(_component_config(section, part.get("name")))}
        except ConfigError:
            continue  # an unknown name: reported when the config is typed
        data[section] = {k: v for k, v in part.items() if k in own or k not in before}
        if "stratified" in own and data[section].get("stratified", False) is None:
            data[section]["stratified"] = own["stratified"].default
    return data


HOST_OVERLAP = ("auto", "off", "exact", "lagged")  # env.host_overlap
INT32_MAX = 2**31 - 1  # env steps, slots, quotas and counters are int32 on the device
SEED_MAX = 2**32 - 1  # jax.random.PRNGKey keeps 32 bits of the seed
# Integer keys of TrainConfig (and its sections) that may be 0; every other integer key is a
# count or a size and must be >= 1 (a new key that may be 0 is added here).
MAY_BE_ZERO = ("seed", "warmup_steps", "checkpoint_every", "distributed.process_id",
               "env.host_workers", "env.host_eval_workers")


def fields_of(node: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(dotted key, value)`` of every field of the config dataclass ``node``, nested
    dataclasses (sections) walked into."""
    for f in fields(node):
        value = getattr(node, f.name)
        if is_dataclass(value):
            yield from fields_of(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def check_numbers(node: Any, prefix: str = "", may_be_zero: Sequence[str] = (),
                  int_max: int | None = None, skip: Sequence[str] = (), ints: bool = True
                  ) -> None:
    """Every float of a typed config (``node``, a dataclass; lists too) is finite and, with
    ``ints``, every integer is >= 1 (>= 0 for the keys in ``may_be_zero``) and at most
    ``int_max``: checked over the schema, so a new key is covered without a check of its
    own. Raises ConfigError naming the key."""
    for key, value in fields_of(node, prefix):
        if key in skip:
            continue
        items = value if isinstance(value, (list, tuple)) else [value]
        shown = list(value) if isinstance(value, (list, tuple)) else value
        if any(isinstance(v, float) and not math.isfinite(v) for v in items):
            raise ConfigError(f"{key} must be a finite number, got {shown}")
        if not ints:
            continue
        whole = [v for v in items if isinstance(v, int) and not isinstance(v, bool)]
        floor = 0 if key in may_be_zero else 1
        if any(v < floor for v in whole):
            raise ConfigError(f"{key} must be >= {floor}, got {shown}")
        if int_max is not None and any(v > int_max for v in whole):
            raise ConfigError(f"{key} must be at most {int_max}, got {shown}")


def total_grad_steps(config: TrainConfig) -> int:
    """Gradient steps of the whole run."""
    return (config.total_steps - config.warmup_steps) // config.env.num_envs * config.grad_steps


def replay_sizes(config: TrainConfig) -> Any:
    """The sizes a sampler is built for (``cuer_jax.replay.ReplaySizes``)."""
    from cuer_jax.replay import ReplaySizes

    return ReplaySizes(config.buffer_capacity, config.batch_size, config.env.num_envs,
                       config.grad_steps, total_grad_steps(config))


def validate(c: TrainConfig) -> None:
    """Refuse settings that cannot work. Each message names the key to change."""
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise ConfigError(message)

    skip = ("paper", "sweep")  # a record of the protocol; checked by cuer_jax.sweep
    # Non-finite floats first: a NaN passes no comparison, an inf passes most of them.
    check_numbers(c, skip=skip, ints=False)
    try:  # each component checks its own section
        c.algo.validate()
        c.sampler.validate(c.batch_size)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    need(0 <= c.seed <= SEED_MAX,
         f"seed must be in [0, {SEED_MAX}] (jax.random.PRNGKey keeps 32 bits), got {c.seed}")
    # Every other integer key is a count or a size (int32 on the device), every float finite.
    check_numbers(c, may_be_zero=MAY_BE_ZERO, int_max=INT32_MAX, skip=("seed", *skip))
    for key in ("run_root", "run_name"):
        need(getattr(c, key) != "", f"{key} must name a directory, got ''"
             + (" (null: the generated name)" if key == "run_name" else ""))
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
    from cuer_jax.replay import ReplayConfigError

    try:  # what the sampler's builder would refuse, before anything is built or written
        c.sampler.check_sizes(replay_sizes(c))
    except ReplayConfigError as err:
        raise ConfigError(f"sampler: {err} (config keys: capacity is buffer_capacity; "
                          "initial_quota is sampler.initial_quota)") from None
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
    need(c.wandb_mode in WANDB_MODES,
         f"wandb_mode must be one of {', '.join(WANDB_MODES)}, got {c.wandb_mode!r}")
    d = c.distributed
    need(0 <= d.process_id < d.num_processes,
         f"distributed.process_id ({d.process_id}) must be in [0, distributed.num_processes="
         f"{d.num_processes})")
    need(c.seeds % d.num_processes == 0,
         f"seeds ({c.seeds}) do not divide over distributed.num_processes ({d.num_processes}): "
         "set seeds to a multiple of it")
    need(d.num_processes == 1 or c.run_name is not None,
         "several processes write one run directory: set run_name (the same on every process)")
    from cuer_jax.envs import RESET_MODES

    need(c.env.resets in RESET_MODES,
         f"env.resets must be one of {', '.join(RESET_MODES)}, got {c.env.resets!r}")
    need(c.env.host_overlap in HOST_OVERLAP,
         f"env.host_overlap must be one of {', '.join(HOST_OVERLAP)}, got "
         f"{c.env.host_overlap!r}")
    _validate_gym_env(c.env)
    from cuer_jax.envs import check_env, uses_host_loop

    if not uses_host_loop(c.env.name, c.env.backend):
        try:  # before anything is built or written
            check_env(c.env.name, c.env.backend)
        except ValueError as err:
            raise ConfigError(f"env: {err} (config keys env.name, env.backend)") from None
        for key in ("host_overlap", "host_pinned", "host_eval_workers"):
            value = getattr(c.env, key)
            need(value == getattr(EnvConfig, key),
                 f"env.{key}={str(value).lower()} is a setting of the Gymnasium host loop; "
                 f"{c.env.name} runs in the jitted loop: drop it")
    if c.sweep:
        sweep.check(c, validate)  # every value point is validated as the run it equals


WANDB_MODES = ("offline", "online")


def check_wandb(c: TrainConfig) -> None:
    """Refuse ``wandb=true`` without the wandb package (found without importing it). Called
    when a run's config is loaded and by the run writer, not by :func:`validate`: a stored
    config that logged to W&B stays readable (for the report) where wandb is not installed."""
    import importlib.util

    if not c.wandb:
        return
    if importlib.util.find_spec("wandb") is None:
        raise ConfigError("wandb=true needs the wandb package, which is not installed: "
                          "pip install -e '.[wandb]' (or set wandb=false)")
    if not c.wandb_project.strip():
        raise ConfigError("wandb_project must name a W&B project, got ''")
    import wandb

    # W&B's own checks of what a run's start would refuse (a project name with '/', a tag
    # over 64 characters), made without a run or the network.
    ours = {"project": "wandb_project", "entity": "wandb_entity", "run_group": "wandb_group",
            "run_tags": "wandb_tags", "mode": "wandb_mode"}
    try:
        wandb.Settings(project=c.wandb_project, entity=c.wandb_entity, run_group=c.wandb_group,
                       run_tags=tuple(c.wandb_tags), mode=c.wandb_mode)
    except Exception as err:  # wandb's UsageError, pydantic's ValidationError
        details = getattr(err, "errors", None)
        if callable(details) and details():
            first = details()[0]
            key = ours.get(str(first.get("loc", ("",))[0]), "a wandb_* key")
            why = str(first.get("msg", err)).removeprefix("Value error, ")
        else:
            key = next((k for field, k in ours.items() if field in str(err).lower()),
                       "a wandb_* key")
            why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"W&B refuses {key}: {why}") from None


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
