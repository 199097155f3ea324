"""Live tensor-storage bytes, counted op by op: the peak of one training step and what it is made of.

A `TorchDispatchMode` sees every aten op, forward, backward (the autograd engine runs backward ops
through the dispatcher) and optimizer alike. Each new storage an op returns is counted once, by its
`nbytes`, and a finaliser on the storage object uncounts it when it is freed. PyTorch keeps one Python
object per live storage, so views share it and the finaliser fires exactly when the memory is released.
This works with real tensors and under `FakeTensorMode` (fake storages report the bytes real ones
would have), where PyTorch's `MemTracker` cannot follow a module called once per timestep (method.md).

Every allocation and release is an event; the peak is an event index, so the breakdown at the peak is
computed afterwards from the intervals [allocated, released) and per-storage tags (parameter, gradient,
optimizer state, saved for backward, input). That keeps the hot path O(1) per op, and lets tags given
late (a gradient is known to be one only once autograd has stored it in `.grad`) still apply to a peak
reached before.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

# Breakdown categories, in order of precedence when one storage has several tags (a weight the
# convolution saves for backward is a parameter, not an activation).
PARAMS_TRAINABLE = "params_trainable"
PARAMS_FROZEN = "params_frozen"
GRADIENTS = "gradients"
OPTIMIZER = "optimizer"
INPUTS = "inputs"
ACTIVATIONS = "activations"
TEMPORARIES = "temporaries"
CATEGORIES = (PARAMS_TRAINABLE, PARAMS_FROZEN, GRADIENTS, OPTIMIZER, INPUTS, ACTIVATIONS, TEMPORARIES)
_RANK = {name: i for i, name in enumerate(CATEGORIES)}


@dataclass
class _Interval:
    """One storage at one size, alive over events [start, end)."""

    uid: int
    nbytes: int
    start: int
    end: int | None = None


@dataclass
class Peak:
    """The largest number of live bytes, and where in the step it was reached."""

    bytes: int = 0
    event: int = -1
    op: str = ""
    phase: str = ""


@dataclass
class _Live:
    uid: int
    interval: _Interval
    finalizer: weakref.finalize = field(repr=False)


class StorageTracker(TorchDispatchMode):
    """Counts live storage bytes of every tensor ops produce, plus tensors registered with `track`.

    device_type: count only storages of tensors on this device type ("cuda" to compare with the CUDA
    allocator, which never sees host tensors); None counts all.
    """

    def __init__(self, device_type: str | None = None) -> None:
        super().__init__()
        self.device_type = device_type
        self.phase = "setup"
        self.current = 0
        self.peak = Peak()
        self._event = 0
        self._next_uid = 0
        self._live: dict[int, _Live] = {}  # id(storage object) -> record, while the storage lives
        self._intervals: list[_Interval] = []
        self._tags: dict[int, str] = {}
        self._closed = False

    # -- counting -----------------------------------------------------------------------------------
    def track(self, tensor: torch.Tensor, tag: str | None = None) -> None:
        """Count `tensor`'s storage if it is not counted yet (tensors made before the mode was entered)."""
        uid = self._see(tensor, "track")
        if uid is not None and tag is not None:
            self.tag_uid(uid, tag)

    def tag(self, tensor: torch.Tensor, tag: str) -> None:
        """Tag the storage behind `tensor` (counting it first if it is new); precedence decides ties."""
        self.track(tensor, tag)

    def tag_uid(self, uid: int, tag: str) -> None:
        if tag not in _RANK:
            raise ValueError(f"unknown category {tag!r}; one of {CATEGORIES}")
        old = self._tags.get(uid)
        if old is None or _RANK[tag] < _RANK[old]:
            self._tags[uid] = tag

    def reset_peak(self) -> None:
        """Start a new peak from what is live now (e.g. after a warm-up step)."""
        self.peak = Peak(self.current, self._event, "reset", self.phase)

    def close(self) -> None:
        """Stop counting releases (storages that outlive the tracker must not touch it)."""
        self._closed = True
        for live in self._live.values():
            live.finalizer.detach()
        self._live.clear()

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        out = func(*args, **(kwargs or {}))
        if isinstance(out, torch.Tensor):  # the common case, without flattening
            self._see(out, func.overloadpacket.__name__)
        else:
            for leaf in tree_leaves(out):
                if isinstance(leaf, torch.Tensor):
                    self._see(leaf, func.overloadpacket.__name__)
        return out

    def _see(self, tensor: torch.Tensor, op: str) -> int | None:
        if self.device_type is not None and tensor.device.type != self.device_type:
            return None
        try:
            storage = tensor.untyped_storage()
        except (NotImplementedError, RuntimeError):  # sparse and other storage-less tensors
            return None
        nbytes = storage.nbytes()
        live = self._live.get(id(storage))
        if live is not None:
            if live.interval.nbytes != nbytes:  # resized in place (`out=` ops, resize_)
                self._close(live)
                self._open(live, nbytes, op)
            return live.uid
        uid = self._next_uid
        self._next_uid += 1
        finalizer = weakref.finalize(storage, self._on_free, id(storage))
        finalizer.atexit = False
        record = _Live(uid, _Interval(uid, 0, 0), finalizer)
        self._live[id(storage)] = record
        self._open(record, nbytes, op)
        return uid

    def _open(self, live: _Live, nbytes: int, op: str) -> None:
        self._event += 1
        live.interval = _Interval(live.uid, nbytes, self._event)
        self._intervals.append(live.interval)
        self.current += nbytes
        if self.current > self.peak.bytes:
            self.peak = Peak(self.current, self._event, op, self._phase_now())

    def _close(self, live: _Live) -> None:
        self._event += 1
        live.interval.end = self._event
        self.current -= live.interval.nbytes

    def _on_free(self, key: int) -> None:
        live = None if self._closed else self._live.pop(key, None)
        if live is not None:
            self._close(live)

    def _phase_now(self) -> str:
        return "backward" if torch._C._current_autograd_node() is not None else self.phase

    # -- reading ------------------------------------------------------------------------------------
    def uid_of(self, tensor: torch.Tensor) -> int | None:
        live = self._live.get(id(tensor.untyped_storage()))
        return live.uid if live is not None else None

    def breakdown(self, event: int | None = None) -> dict[str, int]:
        """Bytes live at `event` (default: the peak) by category; untagged storages are temporaries."""
        at = self.peak.event if event is None else event
        totals = dict.fromkeys(CATEGORIES, 0)
        for interval in self._intervals:
            if interval.start <= at and (interval.end is None or interval.end > at):
                totals[self._tags.get(interval.uid, TEMPORARIES)] += interval.nbytes
        return totals

    def live_bytes(self, uids: Iterable[int], event: int | None = None) -> int:
        """Bytes of the given storages live at `event` (default: the peak)."""
        wanted = set(uids)
        at = self.peak.event if event is None else event
        return sum(
            i.nbytes
            for i in self._intervals
            if i.uid in wanted and i.start <= at and (i.end is None or i.end > at)
        )


def saved_tensor_tagger(tracker: StorageTracker) -> torch.autograd.graph.saved_tensors_hooks:
    """Hooks that tag every tensor autograd saves for backward as an activation (returned unchanged).

    Inside `torch.utils.checkpoint` regions the checkpoint's own hooks take over, so what it recomputes
    in backward is not tagged: it is counted, as a temporary, when it is recomputed.
    """

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        tracker.tag(tensor, ACTIVATIONS)
        return tensor

    def unpack(tensor: torch.Tensor) -> torch.Tensor:
        return tensor

    return torch.autograd.graph.saved_tensors_hooks(pack, unpack)


def tag_all(tracker: StorageTracker, tensors: Iterable[torch.Tensor | None], tag: str) -> None:
    for tensor in tensors:
        if tensor is not None:
            tracker.tag(tensor, tag)
