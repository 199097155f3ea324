"""Peak memory of this process, and of a stage's training steps measured the way the profiler measures.

`peak_memory` is the process as a whole (the CUDA allocator's peak on GPU, the resident-set peak on
CPU: interpreter, libraries and data included). `StepPeak` is the figure comparable to the profiler's
estimate of one step (`ghvae memory --mode measure` uses the same code through `PeakRss`): the peak of
the training steps over the process's own baseline after setup, on CPU from the kernel's anonymous
resident set, on CUDA from the allocator.

The CPU measure (`PeakRss`), Linux only: before the region `gc.collect()` and `malloc_trim(0)` (glibc
hands freed heap pages back, so memory freed before the region is not silently reused inside it), then
the baseline is RssAnon of /proc/self/status and the kernel's high-water mark is reset (5 written to
/proc/self/clear_refs sets VmHWM to the current RSS). After it, the anonymous peak is VmHWM - RssFile -
RssShmem read at the end: VmHWM is the peak of anon + file + shmem, and file pages (mapped library
code) only grow meanwhile, so this is low by at most the file pages the region mapped (recorded).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import resource
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ghvae.errors import GhvaeError

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def peak_memory(device: torch.device) -> dict[str, int | str]:
    if device.type == "cuda":
        return {
            "peak_memory_bytes": int(torch.cuda.max_memory_allocated(device)),
            "peak_memory_source": "cuda_allocator",
        }
    return {
        "peak_memory_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "peak_memory_source": "process_rss",
    }


def rss_unavailable() -> str | None:
    """None if this process can measure its peak anonymous RSS, else why not (one line)."""
    if not sys.platform.startswith("linux"):
        return f"peak RSS is read from Linux's /proc; this is {sys.platform}"
    try:
        _CLEAR_REFS.write_text("5")
    except OSError as error:
        return f"cannot reset the RSS high-water mark ({_CLEAR_REFS}: {error})"
    return None


def rss_status() -> dict[str, int]:
    """The memory fields of /proc/self/status (VmHWM, VmRSS, RssAnon, RssFile, RssShmem, ...) in bytes."""
    out = {}
    for line in _STATUS.read_text().splitlines():
        key, _, value = line.partition(":")
        if key.startswith(("Vm", "Rss")) and value.strip().endswith("kB"):
            out[key] = int(value.split()[0]) * 1024
    return out


def trim() -> None:
    """Collect Python garbage and give freed heap pages back to the kernel (glibc)."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to trim, the baseline holds
        ctypes.CDLL("libc.so.6").malloc_trim(0)


@dataclass
class PeakRss:
    """`with PeakRss() as region: ...`: the region's anonymous RSS peak over its baseline (module docstring)."""

    baseline_bytes: int = 0  # RssAnon when the region started (after trim)
    peak_bytes: int = 0  # anonymous RSS at its peak within the region
    file_growth_bytes: int = 0  # file-backed pages mapped during the region (the measure's uncertainty)
    _file: int = 0

    @property
    def growth_bytes(self) -> int:
        return self.peak_bytes - self.baseline_bytes

    def __enter__(self) -> PeakRss:
        reason = rss_unavailable()
        if reason is not None:
            raise GhvaeError(f"cannot measure peak memory on CPU: {reason}")
        trim()
        before = rss_status()
        self.baseline_bytes, self._file = before["RssAnon"], before["RssFile"]
        _CLEAR_REFS.write_text("5")
        return self

    def __exit__(self, *exc: object) -> None:
        self.peak_bytes = anon_peak()
        self.file_growth_bytes = rss_status()["RssFile"] - self._file


class StepPeak:
    """A training stage's steps, measured as `ghvae memory --mode measure` measures one step.

    The first step of the process is setup (it creates the gradients and AdamW's state, and maps the
    kernels); the baseline is taken after it, and every later step's peak is measured over it. The
    record is `step_peak_growth_bytes`, comparable to the estimate's peak minus what it counts live at
    the step's start (`ghvae memory RUN`); None when the process ran fewer than two steps.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.steps = 0
        self.baseline: int | None = None
        self.peak: int | None = None
        self.reason = None if device.type == "cuda" else rss_unavailable()

    def step(self) -> _Step:
        return _Step(self)

    def record(self) -> dict[str, Any]:
        cuda = self.device.type == "cuda"
        out: dict[str, Any] = {
            "step_peak_growth_bytes": None,
            "step_peak_source": "cuda_allocator" if cuda else "process_rss_anon",
        }
        if self.peak is not None and self.baseline is not None:
            out["step_peak_growth_bytes"] = self.peak - self.baseline
            if cuda:
                out["step_reserved_peak_bytes"] = int(torch.cuda.max_memory_reserved(self.device))
        elif self.reason is not None:
            out["step_peak_unavailable"] = self.reason
        return out


class _Step:
    """One step: the baseline before the first measured step (collect, trim, RssAnon), then per step the
    high-water mark reset before and read after, so checkpoint writes between steps are not counted."""

    def __init__(self, owner: StepPeak) -> None:
        self.owner = owner

    def __enter__(self) -> None:
        owner = self.owner
        if owner.steps == 0 or owner.reason is not None:
            return
        cuda = owner.device.type == "cuda"
        if owner.baseline is None:
            trim()
            if cuda:
                torch.cuda.synchronize(owner.device)
                owner.baseline = torch.cuda.memory_allocated(owner.device)
                torch.cuda.reset_peak_memory_stats(owner.device)
            else:
                owner.baseline = rss_status()["RssAnon"]
        if not cuda:
            _CLEAR_REFS.write_text("5")

    def __exit__(self, *exc: object) -> None:
        owner = self.owner
        owner.steps += 1
        if owner.steps < 2 or owner.reason is not None:
            return
        if owner.device.type == "cuda":
            torch.cuda.synchronize(owner.device)
            owner.peak = int(torch.cuda.max_memory_allocated(owner.device))
        else:
            owner.peak = max(owner.peak or 0, anon_peak())


def anon_peak() -> int:
    """The anonymous RSS peak since the high-water mark was last reset (module docstring)."""
    after = rss_status()
    return max(after["VmHWM"] - after["RssFile"] - after["RssShmem"], after["RssAnon"])
