"""What a backend supplies to the driver (``cuer_jax.driver``): a :class:`Collector`, how
its lanes step their envs and learn for one chunk, how they are evaluated, and what a
checkpoint keeps beside the train state."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from cuer_jax.build import Restored


class Collector(NamedTuple):
    """One backend's part of a run, over this process's lanes. ``carry`` is the backend's
    own: the train state, plus what the host loop keeps on the host (the pending action)."""

    template: Any  # shapes and dtypes of the vmapped train state (what a restore must match)
    start: Callable[[Restored | None], Any]  # fresh (None) or restored -> carry
    chunk: Callable[[Any, bool], tuple[Any, dict]]  # (carry, learn) -> carry, metrics on the host
    # (carry, env steps) -> the call giving the evaluation's returns float [lanes,
    # eval_episodes] and metrics to add to the chunk's row; started from the carry's
    # parameters before it returns, so the next chunk may train before the call is made
    evaluate: Callable[[Any, int], Callable[[], tuple[np.ndarray, dict]]]
    state: Callable[[Any], Any]  # carry -> the train state
    host_state: Callable[[Any], Callable[[], dict] | None]  # what a checkpoint keeps beside it
    close: Callable[[], None]
    evaluates_aside: bool = False  # whether an evaluation runs while the next chunk trains
