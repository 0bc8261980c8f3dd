"""Whole-state checkpoints with orbax, and the rules for resuming a run.

A checkpoint is one orbax step directory ``RUN_DIR/checkpoints/<env_step>/`` with two items:

* ``state``: every leaf of the vmapped :class:`~cuer_jax.build.TrainState` (networks, targets,
  optimiser states, SAC's temperature, the replay storage, the sum-tree and the sampler's
  counters, the env state, the RNG keys and the step counters), saved under names built from
  its pytree path (``agent/critic_params/params/...``, ``storage/data/obs``, ``key``). Of the
  replay storage's transitions only the filled slots are saved (``[lanes, filled, ...]``, the
  most any lane has filled): slots past a lane's ``size`` were never written and hold zeros,
  which a restore puts back, so a run that has filled a tenth of its buffer writes and reads a
  tenth of it;
* ``meta``: JSON with a format tag, the results-relevant config and its fingerprint, each leaf's
  shape, dtype and CRC-32, and the host-side progress (every metrics row written so far and the
  evaluation history), so that a resumed run rewrites its files exactly as they were;
* ``host`` (Gymnasium host-loop runs only): JSON with the host envs' state
  (``host_loop.host_state``: each train env's generator, time-limit count and simulator state,
  and the pending action), its CRC-32 in ``meta``.

Atomicity is orbax's: a step is written into ``<step>.orbax-checkpoint-tmp`` and renamed into
place once complete, so a process killed mid-write leaves a temporary directory that is never
listed as a checkpoint (and is removed when the next run opens the directory). The CRC-32s
catch what orbax does not check: a finalised file that was later truncated or altered.

jax is imported inside the functions that need it, so that the CLI can report a config error
without importing jax.

Arrays are copied to host NumPy before the (asynchronous) write: the training state is donated
to the next jitted chunk, so orbax must never hold a reference to its device buffers. The RNG
keys are raw ``uint32[2]`` arrays (``jax.random.PRNGKey``), which orbax stores like any other
array; typed key arrays (``jax.random.key``) would need ``key_data``/``wrap_key_data``.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import logging
import os
import re
import sys
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from cuer_jax import sweep
from cuer_jax.config import ConfigError, TrainConfig, as_dict, load_over, upgrade
from cuer_jax.run_dir import (
    check_writable,
    checkpoints_dir,
    config_path,
    config_text,
    stored_config,
)

FORMAT = "cuer_jax.train_state"
FORMAT_VERSION = 2  # 2: the storage's filled slots only (meta "filled_slots"); 1: all slots
READS_VERSIONS = (1, 2)

# Keys that may differ on resume because they cannot change the training trajectory:
# evaluation reads the agent with its own key stream (fold_in(seed, step)) and never writes
# the train state; checkpoints, the progress bar, TensorBoard and W&B are host-side only.
# total_steps only moves the end (except for PER, see allowed_on_resume); where the host
# loop's evaluation runs changes when its rows are written, not what they hold.
RESUME_ALLOWED = ("total_steps", "eval_every", "checkpoint_every", "keep_checkpoints",
                  "progress", "tensorboard", "wandb", "wandb_project", "wandb_entity",
                  "wandb_group", "wandb_mode", "wandb_tags", "env.host_eval_workers")
# Not compared at all: the run directory is given by resume= itself; each process of a
# multi-process run resumes its own block (checkpoints/process{id}) with its own id.
RESUME_IGNORED = ("resume", "run_root", "run_name", "distributed.process_id",
                  "distributed.coordinator_address")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (corrupted, foreign, unreadable); the message says
    which one and what to do."""


class CheckpointWriteError(CheckpointError):
    """A checkpoint could not be written (unwritable or full disk)."""


class Progress(NamedTuple):
    """Host-side progress saved with the state (everything the output files are made of)."""

    steps: int  # env steps per seed done
    rows: list[list[dict]]  # rows[seed]: the metrics rows written so far
    eval_steps: list[int]
    eval_returns: list[list[float]]  # [evals][seeds], mean over episodes
    wall_seconds: float
    notes: tuple[str, ...] = ()  # what the summary must tell about the run's history

    @staticmethod
    def empty(seeds: int) -> Progress:
        return Progress(0, [[] for _ in range(seeds)], [], [], 0.0)


# ----------------------------------------------------------------------------- state layout

def _key_name(key: Any) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    raise TypeError(f"unsupported pytree key {key!r}")


def leaf_names(tree: Any) -> list[str]:
    """One ``a/b/c`` name per leaf, in flattening order."""
    import jax

    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    return ["/".join(_key_name(k) for k in path) for path, _ in paths]


def named_leaves(tree: Any) -> dict[str, Any]:
    """``{name: leaf}`` in flattening order (see :func:`leaf_names`)."""
    import jax

    return dict(zip(leaf_names(tree), jax.tree_util.tree_leaves(tree), strict=True))


def layout(named: dict[str, Any]) -> dict[str, list]:
    """``{name: [shape, dtype]}``: what a checkpoint must match to fit a state."""
    return {n: [list(np.shape(x)), str(np.dtype(x.dtype))] for n, x in named.items()}


def rebuild(template: Any, named: dict[str, Any]) -> Any:
    """The pytree of ``template``'s structure with the leaves of ``named``."""
    import jax

    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, [named[n] for n in leaf_names(template)])


def nest(named: dict[str, Any], sep: str = "/") -> dict:
    """Flat ``a/b/c`` names (``sep``-joined) to nested dicts (orbax stores nested dicts of
    arrays)."""
    root: dict = {}
    for name, value in named.items():
        *parents, last = name.split(sep)
        node = root
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return root


def flatten_nested(tree: dict, prefix: str = "") -> dict[str, Any]:
    """Inverse of :func:`nest`."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten_nested(value, name + "/"))
        else:
            out[name] = value
    return out


def checksum(x: np.ndarray) -> int:
    """CRC-32 of the array's bytes (C order)."""
    return zlib.crc32(np.ascontiguousarray(x).view(np.uint8) if x.ndim else x.tobytes())


def filled_slots(state: Any) -> dict[str, int]:
    """``{leaf name: slots}`` for every transition leaf of ``state``'s replay storage (one, or
    one per lane group): the most slots any lane has filled (its ``size``; at least one),
    where that is fewer than the leaf's ``[lanes, capacity, ...]`` capacity. Slots past a
    lane's size have never been written (``replay.storage.add`` fills ``[0, size)``; a lane's
    ring wraps at its ``limit``), so they hold the zeros ``storage.init`` gave them."""
    stores = state.storage.items() if isinstance(state.storage, dict) else [("", state.storage)]
    out = {}
    for group, storage in stores:
        prefix = "/".join(p for p in ("storage", group, "data") if p)
        data = named_leaves(storage.data)
        capacity = np.shape(next(iter(data.values())))[1]
        used = int(np.clip(np.max(np.asarray(storage.size)), 1, capacity))  # orbax: no 0
        if used < capacity:
            out.update({f"{prefix}/{name}": used for name in data})
    return out


def host_copy(x: Any, slots: int | None = None) -> np.ndarray:
    """A NumPy copy of ``x`` (leaves ``[lanes, ...]``); with ``slots``, of ``x[:, :slots]``
    only, copied a lane at a time (a device never holds a second copy of a buffer)."""
    if slots is None:
        return np.array(x, copy=True)
    out = np.empty((x.shape[0], slots, *x.shape[2:]), np.dtype(x.dtype))
    for lane in range(x.shape[0]):
        out[lane] = np.asarray(x[lane, :slots])
    return out


def first_nonfinite(named: dict[str, Any]) -> tuple[int, str] | None:
    """``(seed, name)`` of the first float leaf with a NaN/inf (leading axis = seeds)."""
    for name, x in named.items():
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating):
            bad = ~np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1)
            if bad.any():
                return int(np.nonzero(bad)[0][0]), name
    return None


# ----------------------------------------------------------------------------- resume rules

def results_keys(flat: dict[str, Any]) -> dict[str, Any]:
    """A dotted config without the keys that cannot change the results: those of
    :data:`RESUME_ALLOWED` and :data:`RESUME_IGNORED`, and ``paper.*`` (a record of the
    protocol the config follows)."""
    return {k: v for k, v in flat.items()
            if k not in RESUME_ALLOWED + RESUME_IGNORED and not k.startswith("paper.")}


def relevant_config(config: TrainConfig) -> dict[str, Any]:
    """Dotted ``key: value`` of every config key that can change the results."""
    return results_keys(_flat(as_dict(config)))


def fingerprint(config: TrainConfig) -> str:
    text = json.dumps(relevant_config(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def allowed_on_resume(config: TrainConfig) -> tuple[str, ...]:
    """:data:`RESUME_ALLOWED`, minus total_steps for PER (it sets the beta schedule's length,
    so a longer run would anneal beta differently from the start)."""
    if "per" in sweep.sampler_names(config):  # PER alone, or among sweep.sampler.name's
        return tuple(k for k in RESUME_ALLOWED if k != "total_steps")
    return RESUME_ALLOWED


def upgraded_record(record: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's dotted config record in today's layout (``config.upgrade``): the
    record of a checkpoint written when one schema held every agent and sampler key."""
    return _flat(upgrade(nest(record, sep=".")))


def differing_keys(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``key (old -> new)`` for every dotted key whose value differs."""
    keys = sorted(set(old) | set(new))
    return [f"{k} ({old.get(k)!r} -> {new.get(k)!r})" for k in keys if old.get(k) != new.get(k)]


def check_resumable(stored: TrainConfig, new: TrainConfig, run_dir: Path) -> None:
    """Refuse a resume whose config differs from the stored one outside the allowed keys."""
    old, cur = _flat(as_dict(stored)), _flat(as_dict(new))
    allowed = allowed_on_resume(stored)
    diff = differing_keys(results_keys(old), results_keys(cur))
    if "per" in sweep.sampler_names(stored) and stored.total_steps != new.total_steps:
        diff.append(f"total_steps ({stored.total_steps} -> {new.total_steps}; PER anneals "
                    "beta over total_steps)")
    if diff:
        raise ConfigError(f"cannot resume {run_dir}: the config differs from its config.yaml "
                          f"in {', '.join(diff)}; only {', '.join(allowed)} may change on "
                          "resume (start a new run to change the others)")


def read_run_config(run_dir: Path, overrides: list[str]) -> tuple[TrainConfig, TrainConfig]:
    """``(stored, new)``: the run's ``config.yaml`` and it with ``overrides`` applied.

    Raises ConfigError if ``run_dir`` is not a writable run directory or the overrides are
    not allowed on resume.
    """
    stored = stored_config(run_dir)
    try:
        check_writable(run_dir)  # per process: resumes may share it
    except OSError as err:
        raise ConfigError(f"cannot write the run directory {run_dir} ({err.strerror}): make "
                          "it writable to resume") from None
    new = load_over(config_text(config_path(run_dir)),
                    [o for o in overrides if not o.startswith("resume=")])
    check_resumable(stored, new, run_dir)
    return stored, new


def load_latest(run_dir: Path | str) -> tuple[TrainConfig, Any, Progress]:
    """``(config, state, progress)`` of a run's newest checkpoint, read only (for analysis
    and tests); ``state`` is the vmapped TrainState with NumPy leaves."""
    from cuer_jax import driver, plan

    run_dir = Path(run_dir)
    config = stored_config(run_dir)
    template = driver.state_template(plan.make(config))
    ckpts = Checkpoints(run_dir, config.keep_checkpoints, read_only=True)
    try:
        step = ckpts.latest()
        if step is None:
            raise CheckpointError(f"{run_dir} has no complete checkpoint")
        state, progress = ckpts.restore(step, template, config)
    finally:
        ckpts.close(raise_errors=False)
    return config, state, progress


# ----------------------------------------------------------------------------- orbax I/O

class _UnretrievedFutureFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        # asyncio says "Future" or "Task" depending on which orbax left behind
        return not record.getMessage().startswith(("Future exception was never retrieved",
                                                   "Task exception was never retrieved"))


def quiet_orbax_logging() -> None:
    """The CLI reports checkpoint errors in one line, so silence orbax's own reports of them.

    orbax logs the traceback of a failed write through absl; and after a failed read or write,
    a tensorstore callback may still be scheduled on orbax's already closed asyncio loop, which
    Python prints as "Exception ignored ... RuntimeError: Event loop is closed". Only that
    exception is dropped; every other unraisable exception still reaches the previous hook.
    Likewise a failed write can leave an orbax asyncio future whose exception we already
    reported through ``wait``; when it is garbage-collected asyncio logs "Future (or Task)
    exception was never retrieved" with the traceback. Only asyncio runs orbax's loop here, so
    those records are dropped.
    """
    logging.getLogger("absl").setLevel(logging.CRITICAL)
    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, _UnretrievedFutureFilter) for f in asyncio_log.filters):
        asyncio_log.addFilter(_UnretrievedFutureFilter())
    previous = sys.unraisablehook
    if getattr(previous, "_cuer_jax_filter", False):
        return

    def hook(unraisable: Any) -> None:
        err = unraisable.exc_value
        if isinstance(err, RuntimeError) and str(err) == "Event loop is closed":
            return
        previous(unraisable)

    hook._cuer_jax_filter = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _reason(err: BaseException) -> str:
    """A short cause for an orbax/tensorstore/OS error."""
    text = str(err)
    code = re.search(r"os_error_code='?(\d+)", text)
    if code:
        return os.strerror(int(code.group(1)))
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    unreadable = re.search(r'Error reading "([^"/]+)', text)
    if unreadable:
        return f"{unreadable.group(1)} cannot be read"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return first if len(first) <= 160 else first[:157] + "..."


class Checkpoints:
    """The checkpoints of one run directory (an orbax ``CheckpointManager``)."""

    def __init__(self, run_dir: Path, keep: int, read_only: bool = False,
                 process: int | None = None):
        import orbax.checkpoint as ocp

        self.run_dir = run_dir
        # One directory per process of a multi-process run (each holds its own seeds).
        self.directory = checkpoints_dir(run_dir, process)
        self._ocp = ocp
        # cleanup_tmp_directories: a write interrupted by a kill left <step>.orbax-checkpoint-
        # tmp*; orbax never lists it as a step, and removes it here.
        multi = {}
        import jax

        if jax.process_count() > 1:
            # Under jax.distributed orbax by default lets process 0 write for all and syncs the
            # others at barriers; here each process saves its own seeds, alone.
            me = jax.process_index()
            # The prefix scopes orbax's barrier and signal keys in the shared coordination
            # service per process; without it both processes' managers used the same keys
            # ("awaitable_signals_contract_<op>/...") and one could wait 5 min for a signal the
            # other had already deleted (seen in CI).
            multi["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"process{me}")
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=not read_only, read_only=read_only,
            cleanup_tmp_directories=not read_only, enable_async_checkpointing=True, **multi)
        try:
            self._manager = ocp.CheckpointManager(self.directory.resolve(), options=options)
        except Exception as err:  # orbax raises OSError/ValueError subclasses
            raise CheckpointWriteError(f"cannot open the checkpoint directory {self.directory} "
                                       f"({_reason(err)}): make it writable") from None
        self._pending: int | None = None

    def steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def complete_steps(self) -> list[int]:
        """Steps whose checkpoint is complete on disk (waits for a pending write first)."""
        # A failed write is reported by wait()/close(); here only the disk's content counts.
        with contextlib.suppress(Exception):
            self._manager.wait_until_finished()
        self._manager.reload()
        return self.steps()

    def last_good(self) -> str:
        """Where the newest complete checkpoint is, for error messages."""
        steps = self.complete_steps()
        if not steps:
            return "no checkpoint was written yet"
        return f"the last good checkpoint is {self.path(steps[-1])}"

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, state: Any, progress: Progress, config: TrainConfig,
             host: dict | None = None) -> None:
        """Start writing ``state`` (and the host envs' JSON-able ``host``, if given) at
        ``progress.steps``; returns once the host copy is made.

        Waits for the previous write first, so that its failure names its own step."""
        self.wait()
        filled = filled_slots(state)
        full = named_leaves(state)
        named = {n: host_copy(x, filled.get(n)) for n, x in full.items()}
        meta = {"format": FORMAT, "version": FORMAT_VERSION, "step": progress.steps,
                "fingerprint": fingerprint(config), "config": relevant_config(config),
                "layout": layout(full), "filled_slots": filled,
                "checksums": {n: checksum(x) for n, x in named.items()},
                # a copy: the write is asynchronous and the caller keeps appending rows
                "progress": copy.deepcopy(progress._asdict())}
        args = self._ocp.args
        items = {"state": args.StandardSave(nest(named)), "meta": args.JsonSave(meta)}
        if host is not None:
            meta["host_checksum"] = _json_checksum(host)
            items["host"] = args.JsonSave(host)
        try:
            self._manager.save(progress.steps, args=args.Composite(**items))
        except Exception as err:
            self._pending = None
            raise self._write_error(progress.steps, err) from None
        self._pending = progress.steps

    def wait(self) -> None:
        """Block until the pending write is on disk (raises CheckpointWriteError if it failed)."""
        step, self._pending = self._pending, None
        try:
            self._manager.wait_until_finished()
        except Exception as err:
            raise self._write_error(step, err) from None

    def close(self, raise_errors: bool = True) -> None:
        try:
            self.wait()
        except CheckpointWriteError:
            if raise_errors:
                raise
        finally:
            self._manager.close()

    def _write_error(self, step: int | None, err: BaseException) -> CheckpointWriteError:
        steps = [s for s in self.complete_steps() if s != step]
        last = (f"the last complete checkpoint is step {steps[-1]}" if steps
                else "no complete checkpoint exists yet")
        return CheckpointWriteError(
            f"cannot write checkpoint step {step} to {self.directory} ({_reason(err)}): free "
            f"disk space or make the directory writable; {last}")

    def _corrupted(self, step: int, why: str) -> CheckpointError:
        older = [s for s in self.steps() if s < step]
        fix = (f"resume from step {older[-1]}" if older else "start the run over")
        return CheckpointError(f"checkpoint {self.path(step)} is corrupted ({why}): delete that "
                               f"directory to {fix}")

    def restore(self, step: int, template: Any, config: TrainConfig) -> tuple[Any, Progress]:
        """The state (NumPy leaves, ``template``'s structure) and progress saved at ``step``.

        Raises CheckpointError if the checkpoint is corrupted or belongs to another run.
        """
        import jax

        args = self._ocp.args
        if not (self.path(step) / "meta").is_dir():
            raise CheckpointError(f"{self.path(step)} is not a cuer_jax checkpoint (it has no "
                                  f"'meta' item): remove it from {self.directory}")
        try:
            meta = self._manager.restore(step, args=args.Composite(meta=args.JsonRestore())).meta
        except Exception as err:
            raise self._corrupted(step, f"its metadata cannot be read: {_reason(err)}") from None
        self._check_meta(step, meta, template, config)
        expected = layout(named_leaves(template))
        filled = meta.get("filled_slots", {})  # version 1: every slot was saved
        saved = {n: [s[:1] + [filled[n]] + s[2:] if n in filled else s, d]
                 for n, (s, d) in expected.items()}
        abstract = {n: jax.ShapeDtypeStruct(tuple(s), np.dtype(d)) for n, (s, d) in saved.items()}
        try:
            stored = self._manager.restore(step, args=args.Composite(
                state=args.StandardRestore(nest(abstract)))).state
            named = {n: np.asarray(x) for n, x in flatten_nested(stored).items()}
        except Exception as err:
            raise self._corrupted(step, f"reading its arrays failed: {_reason(err)}") from None
        for name, x in named.items():
            if (layout({name: x})[name] != saved[name]
                    or checksum(x) != meta["checksums"].get(name)):
                raise self._corrupted(step, f"checksum mismatch in {name}")
            if name in filled:  # the never-written slots: zeros, as storage.init made them
                whole = np.zeros(expected[name][0], x.dtype)
                whole[:, :filled[name]] = x
                named[name] = whole
        return rebuild(template, named), Progress(**meta["progress"])

    def restore_host(self, step: int) -> dict | None:
        """The host envs' state saved at ``step`` (a Gymnasium host-loop run), else None.
        Raises CheckpointError if it is corrupted."""
        if not (self.path(step) / "host").is_dir():
            return None
        args = self._ocp.args
        try:
            meta = self._manager.restore(step, args=args.Composite(meta=args.JsonRestore())).meta
            host = self._manager.restore(step, args=args.Composite(host=args.JsonRestore())).host
        except Exception as err:
            raise self._corrupted(step, f"its host env state cannot be read: {_reason(err)}"
                                  ) from None
        if not isinstance(host, dict) or _json_checksum(host) != meta.get("host_checksum"):
            raise self._corrupted(step, "checksum mismatch in its host env state")
        return host

    def _check_meta(self, step: int, meta: Any, template: Any, config: TrainConfig) -> None:
        where = self.path(step)
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CheckpointError(f"{where} is not a cuer_jax checkpoint (no '{FORMAT}' tag): "
                                  f"remove it from {self.directory}")
        if meta.get("version") not in READS_VERSIONS:
            raise CheckpointError(f"{where} has checkpoint format version "
                                  f"{meta.get('version')}, this cuer_jax reads versions "
                                  f"{', '.join(map(str, READS_VERSIONS))}: resume it with the "
                                  "cuer_jax that wrote it")
        missing = ({"fingerprint", "config", "layout", "checksums", "progress"}
                   | ({"filled_slots"} if meta["version"] >= 2 else set())) - set(meta)
        if missing:
            raise self._corrupted(step, f"its metadata lacks {', '.join(sorted(missing))}")
        stored = results_keys(upgraded_record(meta["config"]))  # older ones held paper.*
        if meta["fingerprint"] != fingerprint(config) and stored != relevant_config(config):
            diff = differing_keys(stored, relevant_config(config))
            raise CheckpointError(f"{where} was written by a different run: its config differs "
                                  f"from {config_path(self.run_dir)} in "
                                  f"{', '.join(diff) or 'the fingerprint'}; it does not belong "
                                  "to this run directory: move it away")
        expected = layout(named_leaves(template))
        if meta["layout"] != expected:
            names = sorted(set(expected) | set(meta["layout"]))
            first = next(n for n in names if expected.get(n) != meta["layout"].get(n))
            raise CheckpointError(
                f"{where} holds a different training state than this config builds (first "
                f"difference: {first}: saved {meta['layout'].get(first)}, expected "
                f"{expected.get(first)}); it was written by another cuer_jax version: resume "
                "it with that version")
        filled = meta.get("filled_slots", {})
        if not isinstance(filled, dict) or any(
                n not in expected or not isinstance(k, int) or not 0 <= k <= expected[n][0][1]
                for n, k in filled.items()):
            raise self._corrupted(step, "its filled_slots do not fit the storage's leaves")


def _json_checksum(data: Any) -> int:
    return zlib.crc32(json.dumps(data, sort_keys=True).encode())


def write_rows(path: Path, rows: Iterable[dict]) -> None:
    """Atomically replace ``path`` with one JSON line per row."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
