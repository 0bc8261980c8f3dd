"""A file-system barrier for benchmark processes that share a machine and must time the same
window (``--barrier DIR:N`` of gym_loop.py, peer_td3.py, peer_sbx.py)."""

from __future__ import annotations

import os
import time


def wait_for_peers(barrier: str | None, timeout_s: float = 600) -> None:
    """``DIR:N``: wait until N processes (this one included) have reached this point, or
    ``timeout_s``; None: return at once."""
    if not barrier:
        return
    folder, _, count = barrier.rpartition(":")
    os.makedirs(folder, exist_ok=True)
    open(os.path.join(folder, str(os.getpid())), "w").close()
    deadline = time.time() + timeout_s
    while len(os.listdir(folder)) < int(count) and time.time() < deadline:
        time.sleep(0.05)
