"""The local worker: ``python -m cuer_jax.launchers JOB.json RESULT.json``."""

import os
import sys

from cuer_jax.launchers.job import _worker_main

if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(_worker_main(sys.argv[1:]))
