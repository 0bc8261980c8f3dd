"""Gymnasium sub-envs stepped in parallel by worker processes (the host loop's env pool).

A Gymnasium env's step is mostly Python, so threads cannot run several at once; processes
can. :class:`EnvPool` splits the ``num`` train sub-envs (and the evaluation envs) into
contiguous slices, one per worker process; each worker runs the same in-process classes as
the single-process path (:class:`~cuer_jax.envs.gym_env.TrainEnvs`,
:class:`~cuer_jax.envs.gym_env.EvalEnvs`) on its slice, so every observation, reward, flag,
reset and snapshot is the one the single-process path gives, bit for bit.

Per step the main process writes the actions into shared memory and bumps a sequence number;
each worker, spinning on that number, steps its slice, writes its rows of the packed output
(:func:`~cuer_jax.envs.gym_env.pack`) and publishes the sequence number back. No pickling and
no system call on this path; workers that found nothing to do for a while sleep in
``poll`` instead of spinning. Rare operations (reset, snapshot, restore, close) go through a
pipe per worker, and so does evaluation: each worker is sent its lanes' policies and runs
its evaluation episodes to the end on its own (the policy on its CPU core,
:meth:`~cuer_jax.envs.gym_env.EvalEnvs.run_lanes`), with no exchange per step.

Evaluation aside (:func:`eval_workers`): the pool's last workers may hold the evaluation envs
alone, so that an evaluation runs there while the first workers go on stepping the train envs
(the driver trains the next chunk meanwhile). By default those are the workers the train envs
leave idle: as many train envs per worker as with every worker, on fewer workers.

The flags rely on x86-64's store order (a worker's output rows become visible before its
sequence number); elsewhere :func:`pool_workers` gives 0 (in process).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cuer_jax.envs import gym_env

STEP = 1  # the fast-path operation
SPIN_SECONDS = 0.005  # a worker idle for longer sleeps in poll (slower to wake) instead of spinning
POLL_SECONDS = 0.0005


def pool_workers(requested: int | None, num: int) -> int:
    """Worker processes for ``num`` sub-envs: ``requested`` (0 = in process), or for None
    one per sub-env up to the CPUs this process may use less 2 (the training loop's thread
    and the device runtime's), and 0 where that leaves fewer than 2 or on a processor other
    than x86-64."""
    if requested is not None:
        return max(0, min(int(requested), num))
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if platform.machine().lower() not in ("x86_64", "amd64") or num < 2:
        return 0
    workers = min(num, (cpus or 1) - 2)
    return workers if workers >= 2 else 0


def eval_workers(requested: int | None, workers: int, num: int) -> int:
    """How many of a pool's ``workers`` hold only evaluation envs, running an evaluation
    while the others step the ``num`` train envs (``env.host_eval_workers``): ``requested``
    (at most ``workers - 1``; 0: every worker does both, and training waits for an
    evaluation), or for None the workers beyond the fewest that hold as many train envs each
    as all of them would. Never any for a pool of fewer than 2 workers (or none)."""
    if workers < 2:
        return 0
    if requested is not None:
        return max(0, min(int(requested), workers - 1))
    per_worker = -(-max(num, 1) // workers)
    return workers - -(-max(num, 1) // per_worker)


def _slices(num: int, parts: int) -> list[tuple[int, int]]:
    bounds = np.linspace(0, num, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _view(raw: Any, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


class _Shared:
    """The pool's shared arrays (``multiprocessing.RawArray``; handed to workers at start)."""

    def __init__(self, ctx: Any, num: int, obs_dim: int, action_dim: int,
                 workers: int) -> None:
        self.raw = {
            "action": ctx.RawArray("f", max(num * action_dim, 1)),
            "packed": ctx.RawArray("f", max(num * (2 * obs_dim + 3), 1)),
            "sync": ctx.RawArray("q", 2 + workers),  # [seq, op, done seq per worker]
        }
        self.shapes = (num, obs_dim, action_dim, workers)
        self.attach()

    def attach(self) -> None:
        num, d, a, w = self.shapes
        self.action = _view(self.raw["action"], np.float32, (-1,))[:num * a].reshape(num, a)
        self.packed = _view(self.raw["packed"], np.float32, (-1,))[:num * (2 * d + 3)].reshape(
            num, 2 * d + 3)
        self.sync = _view(self.raw["sync"], np.int64, (2 + w,))

    def __getstate__(self) -> dict[str, Any]:
        return {"raw": self.raw, "shapes": self.shapes}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.raw, self.shapes = state["raw"], state["shapes"]
        self.attach()


def _serve(conn: Any, shared: _Shared, index: int, spec: gym_env.EnvSpec,
           episode_length: int | None, train: tuple[int, int], evals: tuple[int, int],
           seeds: Sequence[int], lane_policy: Callable[[], gym_env.LanePolicy] | None,
           per_lane: int, stepping: int) -> None:
    """A worker's loop: its slice of train envs and of evaluation envs (workers ``stepping``
    and up hold evaluation envs only)."""
    lo, hi = train
    elo, ehi = evals
    # Ctrl-C, `timeout -s INT` and a scheduler's SIGTERM reach the whole process group: the
    # training process answers them (its chunk, a checkpoint, then close); so must not we.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        import jax  # the evaluation policy runs on this worker's CPU, never on an accelerator

        jax.config.update("jax_platforms", "cpu")
        envs = gym_env.TrainEnvs(spec, hi - lo, seeds, episode_length) if hi > lo else None
        eval_envs = gym_env.EvalEnvs(spec, ehi - elo, episode_length, lane_policy, per_lane,
                                     elo) if ehi > elo else None
    except BaseException:  # noqa: BLE001 - reported to the main process, which raises
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    if index >= stepping:  # an evaluation worker aside: no train step to wait for
        while _answer(conn, envs, eval_envs, conn.recv()):
            pass
        return
    sync, done_at = shared.sync, 2 + index
    last, idle_since, spins = 0, time.perf_counter(), 0
    while True:
        seq = int(sync[0])
        if seq != last:
            try:
                if int(sync[1]) == STEP and envs is not None:
                    shared.packed[lo:hi] = gym_env.pack(envs.step(shared.action[lo:hi]))
            except BaseException:  # noqa: BLE001
                conn.send(("error", traceback.format_exc()))
                sync[done_at] = -seq
                return
            sync[done_at] = seq
            last, idle_since = seq, time.perf_counter()
            continue
        spins += 1
        idle = time.perf_counter() - idle_since > SPIN_SECONDS
        if (idle or spins % 64 == 0) and conn.poll(POLL_SECONDS if idle else 0):
            if not _answer(conn, envs, eval_envs, conn.recv()):
                return
            idle_since = time.perf_counter()
        elif not idle:
            os.sched_yield()


def _answer(conn: Any, envs: Any, eval_envs: Any, message: tuple[str, Any]) -> bool:
    """Carry out one pipe command and send its reply; False once the worker is to exit."""
    command, arg = message
    try:
        if command == "close":
            for e in (envs, eval_envs):
                if e is not None:
                    e.close()
            conn.send(("ok", None))
            return False
        conn.send(("ok", _command(envs, eval_envs, command, arg)))
    except BaseException:  # noqa: BLE001 - reported to the main process, which raises
        conn.send(("error", traceback.format_exc()))
    return True


def _command(envs: Any, eval_envs: Any, command: str, arg: Any) -> Any:
    if command == "reset":
        return None if envs is None else envs.reset()
    if command == "snapshot":
        return None if envs is None else envs.snapshot()
    if command == "restore":
        return None if envs is None else envs.restore(arg)
    if command == "eval_lanes":
        return None if eval_envs is None else eval_envs.run_lanes(*arg)
    raise ValueError(f"unknown env pool command {command!r}")


class EnvPool:
    """``num`` train sub-envs and ``eval_num`` evaluation envs over ``workers`` processes,
    with :class:`~cuer_jax.envs.gym_env.TrainEnvs`' and ``EvalEnvs``' interfaces; the last
    ``aside`` of them (:func:`eval_workers`) hold the evaluation envs alone."""

    def __init__(self, spec: gym_env.EnvSpec, num: int, reset_seeds: Sequence[int],
                 episode_length: int | None, workers: int, eval_num: int = 0,
                 lane_policy: Callable[[], gym_env.LanePolicy] | None = None,
                 per_lane: int = 1, aside: int = 0) -> None:
        if len(reset_seeds) != num:
            raise ValueError(f"need {num} reset seeds, got {len(reset_seeds)}")
        self.spec, self.num, self.eval_num = spec, num, eval_num
        ctx = mp.get_context("spawn")
        self.workers = max(1, min(workers, max(num, eval_num)))
        self.aside = max(0, min(aside, self.workers - 1)) if eval_num else 0
        stepping = self.workers - self.aside  # workers 0 .. stepping - 1 step the train envs
        self.train_slices = _slices(num, stepping) + [(0, 0)] * self.aside
        self.eval_slices = ([(0, 0)] * stepping + _slices(eval_num, self.aside)
                            if self.aside else _slices(eval_num, self.workers))
        self.stepping = list(range(stepping))
        self.evaluating = [k for k, (lo, hi) in enumerate(self.eval_slices) if hi > lo]
        self.per_lane = per_lane
        self.shared = _Shared(ctx, num, spec.obs_dim, spec.action_dim, stepping)
        self.seq = 0
        self.conns, self.procs = [], []
        try:
            for k, ((lo, hi), ev) in enumerate(zip(self.train_slices, self.eval_slices,
                                                   strict=True)):
                ours, theirs = ctx.Pipe()
                proc = ctx.Process(target=_serve, daemon=True, name=f"cuer_jax-env-{k}", args=(
                    theirs, self.shared, k, spec, episode_length, (lo, hi), ev,
                    list(reset_seeds[lo:hi]), lane_policy, per_lane, stepping))
                proc.start()
                theirs.close()
                self.conns.append(ours)
                self.procs.append(proc)
            for k in range(self.workers):
                self._reply(k)
        except BaseException:
            self.close()
            raise

    # -- plumbing -------------------------------------------------------------------------
    def _reply(self, k: int) -> Any:
        conn = self.conns[k]
        while not conn.poll(1.0):
            if not self.procs[k].is_alive():
                raise RuntimeError(f"env pool worker {k} exited (code "
                                   f"{self.procs[k].exitcode})")
        status, value = conn.recv()
        if status == "error":
            raise RuntimeError(f"env pool worker {k} failed:\n{value}")
        return value

    def _all(self, command: str, args: Sequence[Any] | None = None) -> list[Any]:
        """``command`` to each train-stepping worker (``args[k]`` for worker k)."""
        for k in self.stepping:
            self.conns[k].send((command, None if args is None else args[k]))
        return [self._reply(k) for k in self.stepping]

    def _fast(self, op: int) -> None:
        sync = self.shared.sync
        self.seq += 1
        sync[1] = op
        sync[0] = self.seq  # after the inputs and the op: workers read them once they see it
        done, t0, spins = sync[2:], time.perf_counter(), 0
        while True:
            low = int(done.min())
            if low == self.seq:
                return
            if low < 0:
                self._reply(int(np.argmin(done)))  # raises with the worker's traceback
            spins += 1
            if spins % 4096 == 0 and time.perf_counter() - t0 > 1.0:
                for k, proc in enumerate(self.procs):
                    if not proc.is_alive():
                        raise RuntimeError(f"env pool worker {k} exited (code "
                                           f"{proc.exitcode})")
            os.sched_yield()

    # -- TrainEnvs' interface -------------------------------------------------------------
    def reset(self) -> np.ndarray:
        parts = [p for p in self._all("reset") if p is not None]
        return np.concatenate(parts).astype(np.float32, copy=False)

    def step_packed(self, env_action: np.ndarray) -> np.ndarray:
        """Actions ``[num, A]`` -> the packed step ``[num, 2*obs_dim + 3]`` (a copy)."""
        self.shared.action[:] = env_action
        self._fast(STEP)
        return self.shared.packed.copy()

    def step(self, env_action: np.ndarray) -> gym_env.HostStep:
        return gym_env.unpack(self.step_packed(env_action), self.spec.obs_dim)

    def snapshot(self) -> dict[str, Any]:
        parts = [p for p in self._all("snapshot") if p is not None]
        out = dict(parts[0])
        out["num"] = self.num
        for key in ("rng", "elapsed", "physics"):
            out[key] = [x for p in parts for x in p[key]]
        return out

    def restore(self, snapshot: dict[str, Any]) -> np.ndarray | None:
        if (snapshot.get("env_id"), snapshot.get("num")) != (self.spec.env_id, self.num):
            raise ValueError(f"the checkpoint holds {snapshot.get('num')} sub-envs of "
                             f"{snapshot.get('env_id')}, this run has {self.num} of "
                             f"{self.spec.env_id}")
        parts = []
        for lo, hi in self.train_slices[:len(self.stepping)]:
            part = dict(snapshot, num=hi - lo)
            for key in ("rng", "elapsed", "physics"):
                part[key] = snapshot[key][lo:hi]
            parts.append(part)
        fresh = [f for f in self._all("restore", parts) if f is not None]
        return np.concatenate(fresh).astype(np.float32, copy=False) if fresh else None

    # -- EvalEnvs' interface --------------------------------------------------------------
    def run_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                  ) -> tuple[np.ndarray, int]:
        """:meth:`~cuer_jax.envs.gym_env.EvalEnvs.run_lanes` over all evaluation envs
        (``policies``: one per lane), each worker running its slice to the end."""
        return self.start_lanes(policies, reset_seeds)()

    def start_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                    ) -> Callable[[], tuple[np.ndarray, int]]:
        """:meth:`run_lanes` started: returns the call that waits for its result. Only with
        evaluation workers aside may train steps come in between."""
        k = self.per_lane
        for w in self.evaluating:
            lo, hi = self.eval_slices[w]
            self.conns[w].send(("eval_lanes", (list(policies[lo // k:(hi - 1) // k + 1]),
                                               list(reset_seeds[lo:hi]))))

        def result() -> tuple[np.ndarray, int]:
            parts = [self._reply(w) for w in self.evaluating]
            return np.concatenate([r for r, _ in parts]), max(n for _, n in parts)

        return result

    def close(self) -> None:
        for k, conn in enumerate(self.conns):
            try:
                if self.procs[k].is_alive():
                    conn.send(("close", None))
                    if conn.poll(5.0):
                        conn.recv()
            except (OSError, EOFError):
                pass
        for proc in self.procs:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
        for conn in self.conns:
            conn.close()
        self.conns, self.procs = [], []


class PooledEval:
    """:class:`~cuer_jax.envs.gym_env.EvalEnvs`' ``run_lanes`` / ``start_lanes`` on an
    :class:`EnvPool`'s evaluation envs; ``aside``: whether they run beside the train steps."""

    def __init__(self, pool: EnvPool) -> None:
        self.pool, self.spec, self.num = pool, pool.spec, pool.eval_num
        self.aside = pool.aside > 0

    def run_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                  ) -> tuple[np.ndarray, int]:
        return self.pool.run_lanes(policies, reset_seeds)

    def start_lanes(self, policies: Sequence[Any], reset_seeds: Sequence[int]
                    ) -> Callable[[], tuple[np.ndarray, int]]:
        return self.pool.start_lanes(policies, reset_seeds)

    def close(self) -> None:  # the pool closes its workers
        pass


def make_envs(spec: gym_env.EnvSpec, num: int, reset_seeds: Sequence[int], eval_num: int,
              episode_length: int | None = None, workers: int | None = None,
              lane_policy: Callable[[], gym_env.LanePolicy] | None = None, per_lane: int = 1,
              aside: int | None = 0) -> tuple[Any, Any]:
    """The train sub-envs (``TrainEnvs``' interface) and ``eval_num`` lane-major evaluation
    envs, ``per_lane`` per lane (``EvalEnvs``' ``run_lanes`` / ``start_lanes`` with
    ``lane_policy``): in this process, or over worker processes (:class:`EnvPool`) when
    ``workers`` (None: chosen from the CPUs, see :func:`pool_workers`) is at least 1, of
    which :func:`eval_workers` of ``aside`` evaluate beside the train steps. All give the
    same numbers."""
    n, n_aside = layout(num, eval_num, workers, aside)
    if n == 0:
        return (gym_env.TrainEnvs(spec, num, reset_seeds, episode_length),
                gym_env.EvalEnvs(spec, eval_num, episode_length, lane_policy, per_lane))
    pool = EnvPool(spec, num, reset_seeds, episode_length, n, eval_num, lane_policy, per_lane,
                   n_aside)
    return pool, PooledEval(pool)


def layout(num: int, eval_num: int, workers: int | None, aside: int | None) -> tuple[int, int]:
    """``(worker processes, of them evaluating aside)`` that :func:`make_envs` starts for
    ``num`` train and ``eval_num`` evaluation envs (0 workers: all in this process)."""
    n = min(pool_workers(workers, max(num, eval_num)), max(num, eval_num))
    return n, (eval_workers(aside, n, num) if eval_num else 0)
