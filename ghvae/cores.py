"""The CPU cores this process may run on: what job threads and trial workers are sized by."""

from __future__ import annotations

import os


def available_cores() -> int:
    """Cores in this process's affinity mask (a container's or taskset's share), else the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
