"""PyBullet's C code prints to the process's own stdout and stderr ("pybullet build time: ...",
"argv[0]="), past Python's streams; this silences those file descriptors around the calls that do."""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager


@contextmanager
def native_output_silenced():
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)
