"""The memory table: one row per K, every variant profiled, the paper's figures beside ours.

Saved memory is the paper's measure (appendix A.1): (end-to-end - greedy) / greedy, in % of greedy.
GB are 10^9 bytes.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ghvae.config import ModelConfig
from ghvae.errors import GhvaeError
from ghvae.precision import dtype_name
from profiling.measure import MMAP_THRESHOLD_BYTES
from profiling.step import (
    PAPER_CONDITIONS,
    VARIANTS,
    Conditions,
    StepProfile,
    Variant,
    build_stage,
    profile_step,
)
from profiling.tracker import (
    ACTIVATIONS,
    GRADIENTS,
    INPUTS,
    OPTIMIZER,
    PARAMS_FROZEN,
    PARAMS_TRAINABLE,
    TEMPORARIES,
)

GB = 1e9

# Appendix A.1, table "memory": batch 1 per GPU, horizon 10, two context frames, 64x64x3 frames.
PAPER_E2E_GB = {1: 3.44, 2: 4.63, 3: 5.79, 4: 13.57, 5: 19.99, 6: 28.34}
PAPER_GREEDY_GB = {1: 3.44, 2: 3.46, 3: 4.23, 4: 9.20, 5: 13.60, 6: 17.05}
PAPER_SAVED_PCT = {1: 0.0, 2: 33.8, 3: 36.9, 4: 47.5, 5: 47.0, 6: 66.2}
PAPER_PARAMS_K6 = 599_000_000

GREEDY_VARIANTS = tuple(name for name, v in VARIANTS.items() if v.mode == "greedy")


def saved_pct(e2e: float, other: float) -> float:
    """The paper's measure: memory saved in % of the cheaper configuration's memory."""
    return 100.0 * (e2e - other) / other if other else 0.0


@dataclass
class Row:
    """One K: every variant's profile; `e2e` and `greedy` are the paper's two columns."""

    modules: int
    profiles: dict[str, StepProfile]
    shared: dict[str, str] = field(default_factory=dict)  # variant -> the variant it is identical to

    def peak(self, name: str) -> int:
        return self.profiles[name].peak_bytes

    @property
    def params(self) -> int:
        """Parameters of the whole stage-K model as end-to-end training holds it."""
        return (self.profiles.get("e2e") or next(iter(self.profiles.values()))).params

    def best_greedy(self) -> str | None:
        names = [n for n in self.profiles if n in GREEDY_VARIANTS]
        return min(names, key=self.peak) if names else None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"modules": self.modules, "params": self.params}
        if "e2e" in self.profiles:
            out["e2e_gb"] = self.peak("e2e") / GB
        if "greedy" in self.profiles:
            out["greedy_gb"] = self.peak("greedy") / GB
        if "e2e" in self.profiles and "greedy" in self.profiles:
            out["saved_pct"] = saved_pct(self.peak("e2e"), self.peak("greedy"))
        best = self.best_greedy()
        if best and "e2e" in self.profiles:
            out["best_greedy"] = best
            out["best_greedy_gb"] = self.peak(best) / GB
            out["best_saved_pct"] = saved_pct(self.peak("e2e"), self.peak(best))
        for name in ("e2e", "greedy"):
            if name in self.profiles:
                out[f"{name}_breakdown_gb"] = {k: v / GB for k, v in self.profiles[name].breakdown.items()}
        out["variants"] = {
            name: {
                "label": VARIANTS[name].label if name in VARIANTS else name,
                "peak_gb": p.peak_bytes / GB,
                "saved_pct": saved_pct(self.peak("e2e"), p.peak_bytes) if "e2e" in self.profiles else None,
                "breakdown_gb": {k: v / GB for k, v in p.breakdown.items()},
                "peak_phase": p.peak_phase,
                "peak_op": p.peak_op,
                "params": p.params,
                "trainable_params": p.trainable_params,
                "frozen_grad_bytes": p.frozen_grad_bytes,
                "frozen_optimizer_bytes": p.frozen_optimizer_bytes,
                "source": p.source,
                "same_as": self.shared.get(name),
                **_measured_dict(p),
            }
            for name, p in self.profiles.items()
        }
        if self.modules in PAPER_E2E_GB:
            out["paper"] = {
                "e2e_gb": PAPER_E2E_GB[self.modules],
                "greedy_gb": PAPER_GREEDY_GB[self.modules],
                "saved_pct": PAPER_SAVED_PCT[self.modules],
            }
        return out


def _measured_dict(p: StepProfile) -> dict[str, Any]:
    """Mode measure: the independent measure beside the estimate (total and the step's growth)."""
    if not p.measured:
        return {}
    m = p.measured
    return {
        "measured_gb": m["peak_bytes"] / GB,
        "measured_source": m["source"],
        "estimate_over_measured": p.ratio,
        "estimate_growth_gb": (p.peak_bytes - p.start_bytes) / GB,
        "measured_growth_gb": m["growth_bytes"] / GB,
        "measured_malloc_mmap_threshold_bytes": m.get("malloc_mmap_threshold_bytes"),
        **(
            {
                "default_allocator_measured_gb": m["default_allocator"]["peak_bytes"] / GB,
                "heap_retained_gb": m["heap_retained_bytes"] / GB,
            }
            if "default_allocator" in m
            else {}
        ),
        "measured": m,
    }


# -- running the profiles ----------------------------------------------------------------------------
def _identity(config: ModelConfig, variant: Variant, built: dict[tuple, tuple] | None = None) -> tuple:
    """What decides a profile: two variants with the same identity run the very same step.

    At K = 1 nothing is frozen, so greedy with or without cache, bf16 or checkpointed frozen decoders
    is the same step as end-to-end; it is profiled once and shared. `built` caches the meta-device
    builds, which depend only on the mode and the cache.
    """
    key = (config.num_modules, variant.mode, variant.cache)
    if built is None or key not in built:
        with torch.device("meta"):
            model, params, cached = build_stage(config, variant)
        names = {id(p): n for n, p in model.named_parameters()}
        entry = (
            tuple(sorted(names[id(p)] for p in params)),
            tuple(sorted(names.values())),
            cached,
            model.frozen,
        )
        if built is None:
            return (*entry, variant.options)
        built[key] = entry
    trainable, all_params, cached, frozen = built[key]
    options = variant.options
    return (
        trainable,
        all_params,
        cached,
        frozen,
        options.frozen_dtype if frozen else None,
        options.checkpoint_frozen_decoders if frozen else False,
        options.checkpoint_trainable,
    )


_FORK_REFUSED = "autograd's threading in combination with fork"


def _run_one(task: tuple[ModelConfig, str, Conditions, str]) -> StepProfile | None:
    """A worker's task; None when autograd refuses to run in a forked child (the parent reruns it)."""
    config, name, conditions, mode = task
    torch.set_num_threads(1)
    try:
        return profile_step(config, name, conditions, mode)
    except RuntimeError as error:
        if _FORK_REFUSED in str(error):  # the parent had run a backward pass before forking
            return None
        raise


def _tiny_backward() -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    try:
        with FakeTensorMode():
            x = torch.ones(1, requires_grad=True)
            (x * 2).sum().backward()
    except RuntimeError:
        os._exit(1)
    os._exit(0)


def autograd_survives_fork() -> bool:
    """Whether a forked child can run a fake backward pass.

    Fake tensors live on the meta device, whose backward runs on an autograd device thread; once this
    process has started those threads (any earlier fake backward), PyTorch refuses them in a fork.
    """
    child = multiprocessing.get_context("fork").Process(target=_tiny_backward)
    child.start()
    child.join()
    return child.exitcode == 0


def warm_up_fake_mode() -> None:
    """Load what FakeTensorMode loads on first use, with forward-only ops (no autograd engine)."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode(), torch.no_grad():
        x = torch.nn.functional.conv2d(torch.empty(1, 8, 4, 4), torch.empty(8, 8, 3, 3), padding=1)
        torch.nn.functional.group_norm(x, 2).sum()


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def build_rows(
    configs: dict[int, ModelConfig],
    variants: Iterable[str],
    conditions: Conditions = PAPER_CONDITIONS,
    mode: str = "estimate",
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> list[Row]:
    """Profile every (K, variant); identical steps once. jobs > 1 runs estimates in worker processes."""
    variants = list(variants)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise GhvaeError(f"unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")
    tasks: dict[tuple, tuple[ModelConfig, str, Conditions, str]] = {}
    alias: dict[tuple[int, str], tuple] = {}
    built: dict[tuple, tuple] = {}
    for k, config in configs.items():
        for name in variants:
            if VARIANTS[name].mode == "greedy" and not config.hierarchical:
                continue
            key = (k, _identity(config, VARIANTS[name], built))
            alias[(k, name)] = key
            tasks.setdefault(key, (config, name, conditions, mode))
    # Largest K first (and end-to-end, the slowest, first within a K), so a pool ends on short tasks.
    rank = {name: i for i, name in enumerate(VARIANTS)}
    order = sorted(tasks, key=lambda key: (-key[0], rank[tasks[key][1]]))
    results: dict[tuple, StepProfile] = {}

    def done(key: tuple, profile: StepProfile) -> None:
        results[key] = profile
        if progress:
            measured = f", measured {profile.measured['peak_bytes'] / GB:.2f} GB" if profile.measured else ""
            progress(f"K={key[0]} {profile.variant}: {profile.peak_bytes / GB:.2f} GB{measured}")

    use_pool = jobs > 1 and mode == "estimate" and len(order) > 2
    if use_pool and "fork" in multiprocessing.get_all_start_methods():
        # fork shares the parent's imports, and FakeTensorMode's one-time warm-up (seconds of lazy
        # imports) is paid once, before the fork, instead of once per worker. It runs no backward:
        # autograd refuses to run a fake backward in a child forked after the parent ran one, in which
        # case (a library caller that profiled before) the profiles run here, one after the other.
        # Estimates allocate nothing, so the fork copies nothing.
        warm_up_fake_mode()
        use_pool = autograd_survives_fork()
    if use_pool:
        with multiprocessing.get_context("fork").Pool(min(jobs, len(order))) as pool:
            refused = []
            for key, profile in zip(order, pool.imap(_run_one, [tasks[key] for key in order]), strict=True):
                if profile is None:
                    refused.append(key)
                else:
                    done(key, profile)
        for key in refused:
            done(key, profile_step(*tasks[key]))
    else:
        for key in order:
            done(key, profile_step(*tasks[key]))
    rows = []
    for k in configs:
        profiles, shared = {}, {}
        for name in variants:
            key = alias.get((k, name))
            if key is None:
                continue
            profiles[name] = results[key]
            if results[key].variant != name:
                shared[name] = results[key].variant
        rows.append(Row(k, profiles, shared))
    return rows


# -- text -----------------------------------------------------------------------------------------------
SHORT = {
    "e2e": "e2e",
    "e2e_ckpt": "e2e ckpt",
    "greedy": "greedy",
    "greedy_cache": "+cache",
    "greedy_bf16": "bf16",
    "greedy_ckpt": "ckpt dec",
    "greedy_all": "all",
}


LEGEND = {
    "e2e": "end-to-end",
    "e2e_ckpt": "end-to-end with activation checkpointing of the encoders, decoders and z-projection "
    "(the recurrent prior and the posterior are not wrapped)",
    "greedy": "stage K with modules 1..K-1 frozen",
    "greedy_cache": "greedy, frozen encoders' features read from the feature cache (encoders not loaded)",
    "greedy_bf16": "greedy, frozen modules held in bfloat16",
    "greedy_ckpt": "greedy, frozen decoders activation-checkpointed",
    "greedy_all": "greedy with cache + bf16 + checkpointed frozen decoders",
}


def _unit(rows: list[Row]) -> tuple[str, float]:
    """GB for the paper's scale, MB for small models, so that the table never reads 0.00."""
    largest = max((p.peak_bytes for r in rows for p in r.profiles.values()), default=0)
    return ("GB", GB) if largest >= 1e9 else ("MB", 1e6)


def _cell(value: float | None, scale: float, width: int) -> str:
    return f"{value / scale:>{width}.2f}" if value is not None else f"{'-':>{width}}"


def _count(n: int) -> str:
    return f"{n / 1e6:.0f}M" if n >= 1e7 else f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.1f}k"


def format_table(rows: list[Row], conditions: Conditions, title: str = "") -> str:
    """The table a user reads: peaks per K for every variant, saved %, and the paper's figures."""
    names = [n for n in VARIANTS if any(n in r.profiles for r in rows)]
    unit, scale = _unit(rows)
    digits = 2 if unit == "GB" else 0  # the paper's figures have 3 significant digits
    devices = sorted({p.device for r in rows for p in r.profiles.values()})
    precision = f"autocast {dtype_name(conditions.autocast)}" if conditions.autocast else "fp32"
    training = (
        (", on its own rollouts" if conditions.rollout else "")
        + (f", SSIM weight {conditions.ssim_weight:g}" if conditions.ssim_weight else "")
        + (f", weight average {conditions.ema_decay:g}" if conditions.ema_decay else "")
    )
    lines = [title] if title else []
    lines.append(
        f"peak memory of one training step in {unit} (10^{len(str(int(scale))) - 1} bytes): batch {conditions.batch_size}, "
        f"horizon {conditions.horizon}, {conditions.context} context frames{training}, {', '.join(devices)}, {precision}"
    )
    head = f"{'K':>2} {'params':>7} " + " ".join(f"{SHORT[n]:>8}" for n in names)
    head += f" {'saved%':>7} {'best%':>7} | {'paper e2e':>9} {'greedy':>6} {'saved%':>6}"
    lines.append(head)
    lines.append("-" * len(head))
    for row in rows:
        d = row.to_dict()
        cells = " ".join(_cell(row.peak(n) if n in row.profiles else None, scale, 8) for n in names)
        saved = f"{d['saved_pct']:>7.1f}" if "saved_pct" in d else f"{'-':>7}"
        best = f"{d['best_saved_pct']:>7.1f}" if "best_saved_pct" in d else f"{'-':>7}"
        paper = d.get("paper")
        paper_cells = (
            f"{paper['e2e_gb'] * GB / scale:>9.{digits}f} {paper['greedy_gb'] * GB / scale:>6.{digits}f} "
            f"{paper['saved_pct']:>6.1f}"
            if paper
            else f"{'-':>9} {'-':>6} {'-':>6}"
        )
        lines.append(f"{row.modules:>2} {_count(row.params):>7} {cells} {saved} {best} | {paper_cells}")
    lines.append("")
    lines += [f"{SHORT[n]:>8}: {LEGEND[n]}" for n in names]
    lines.append(
        "  saved%: (e2e - greedy) / greedy, the paper's measure; best%: the same for the cheapest greedy "
        "variant; paper: appendix A.1, in the table's unit"
    )
    if any("emulated" in d for d in devices):
        lines.append(
            "  cuda (emulated on cpu): no GPU here, so the CUDA step's choices (foreach AdamW) run on fake CPU "
            "tensors; autocast then follows CPU autocast's op lists"
        )
    return "\n".join(lines)


def format_comparison(rows: list[Row]) -> str:
    """Mode measure: each profiled step's estimate beside its independent measure, and their ratio; on
    CPU also the default allocator's peak and what its heap keeps beyond the step's tensors."""
    unit, scale = _unit(rows)
    measured = [
        (r.modules, n, p) for r in rows for n, p in r.profiles.items() if n not in r.shared and p.measured
    ]
    sources = sorted({p.measured["source"] for _, _, p in measured})
    heap = all("default_allocator" in p.measured for _, _, p in measured)
    lines = [
        f"estimate vs independent measure ({unit}); measure: {', '.join(sources)} of the step in a fresh "
        "process (profiling/measure.py). peak: over the process after imports (parameters, gradients and "
        "optimizer state included, as in the estimate); growth: over the process after setup and a "
        "warm-up step (what the profiled step adds)",
    ]
    if heap:
        lines.append(
            f"measured with glibc's mmap threshold at {MMAP_THRESHOLD_BYTES >> 20} MiB (freed tensors go back "
            "to the kernel); default alloc: the same step with the default allocator, which keeps freed "
            "activations in its heap; retained: the difference, memory no tensor holds"
        )
    head = (
        f"{'K':>2} {'variant':<13} {'estimate':>9} {'measured':>9} {'est/meas':>8} "
        f"{'est grow':>9} {'meas grow':>9} {'est/meas':>8}"
    ) + (f" {'default':>9} {'retained':>9}" if heap else "")
    lines += [head, "-" * len(head)]
    for modules, name, p in measured:
        m, grow = p.measured, p.peak_bytes - p.start_bytes
        grow_ratio = grow / m["growth_bytes"] if m["growth_bytes"] > 0 else float("nan")
        line = (
            f"{modules:>2} {name:<13} {_cell(p.peak_bytes, scale, 9)} {_cell(m['peak_bytes'], scale, 9)} "
            f"{p.ratio:>8.3f} {_cell(grow, scale, 9)} {_cell(m['growth_bytes'], scale, 9)} {grow_ratio:>8.3f}"
        )
        if heap:
            line += (
                f" {_cell(m['default_allocator']['peak_bytes'], scale, 9)}"
                f" {_cell(m['heap_retained_bytes'], scale, 9)}"
            )
        lines.append(line)
    return "\n".join(lines)


def format_breakdown(rows: list[Row]) -> str:
    """Where the bytes go: what is live at each peak, and when in the step the peak is reached."""
    unit, scale = _unit(rows)
    lines = [
        f"where the bytes go at each peak ({unit}): parameters trainable / frozen, gradients, optimizer state "
        "(AdamW exp_avg, exp_avg_sq, step; the weight average with ema_decay), activations saved for "
        "backward, inputs (the batch and cached features), temporaries (everything else live: outputs not saved, recomputed activations, "
        "gradients of activations)"
    ]
    head = (
        f"{'K':>2} {'variant':<13} {'peak':>8} {'saved%':>7} {'P train':>7} {'P froz':>7} {'grads':>7} "
        f"{'optim':>7} {'activ':>7} {'inputs':>7} {'temps':>7}  peak reached in"
    )
    lines.append(head)
    lines.append("-" * len(head))
    categories = (PARAMS_TRAINABLE, PARAMS_FROZEN, GRADIENTS, OPTIMIZER, ACTIVATIONS, INPUTS, TEMPORARIES)
    for row in rows:
        for name, p in row.profiles.items():
            if name in row.shared:
                continue
            saved = saved_pct(row.peak("e2e"), p.peak_bytes) if "e2e" in row.profiles else None
            same = [n for n, target in row.shared.items() if target == name]
            cells = " ".join(_cell(p.breakdown[c], scale, 7) for c in categories)
            lines.append(
                f"{row.modules:>2} {name:<13} {_cell(p.peak_bytes, scale, 8)} "
                f"{'–' if saved is None else f'{saved:.1f}':>7} {cells}  {p.peak_phase} ({p.peak_op})"
                + (f"; also {', '.join(same)}" if same else "")
            )
    lines.append("")
    lines.append(
        "A peak in the forward pass holds no gradients (stage_step sets them to None before the forward, "
        "so the previous step's are freed) but every activation saved for backward so far; a peak in "
        "backward holds the new gradients "
        "as they accumulate and, with checkpointing, the recomputed activations of one checkpointed "
        "decoder; a peak in the optimizer step holds its temporaries (foreach AdamW on CUDA: one more copy "
        "of the trainable parameters)."
    )
    return "\n".join(lines)


# -- plot -----------------------------------------------------------------------------------------------
def plot_rows(rows: list[Row], path: Path, title: str = "") -> None:
    """Left: both curves (every other variant thinner) against K with the paper's two; right: saved %."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ks = [r.modules for r in rows]
    unit, scale = _unit(rows)
    fig, (ax, right) = plt.subplots(1, 2, figsize=(12, 4.8), dpi=110, gridspec_kw={"width_ratios": [3, 2]})
    styles: dict[str, dict[str, Any]] = {
        "e2e": {"color": "tab:red", "lw": 2.4, "marker": "o"},
        "greedy": {"color": "tab:blue", "lw": 2.4, "marker": "o"},
        "e2e_ckpt": {"color": "tab:red", "lw": 1.2, "ls": "--", "marker": "."},
        "greedy_cache": {"color": "tab:cyan", "lw": 1.2, "marker": "."},
        "greedy_bf16": {"color": "tab:purple", "lw": 1.2, "marker": "."},
        "greedy_ckpt": {"color": "tab:green", "lw": 1.2, "marker": "."},
        "greedy_all": {"color": "tab:olive", "lw": 1.6, "marker": "s"},
    }
    paper = {"lw": 1.5, "ls": ":", "marker": "x"}
    for name in VARIANTS:
        points = [(r.modules, r.peak(name) / scale) for r in rows if name in r.profiles]
        if points:
            x, y = zip(*points, strict=True)
            ax.plot(x, y, label=f"ours: {VARIANTS[name].label}", **styles[name])
    paper_ks = [k for k in ks if k in PAPER_E2E_GB]
    if paper_ks and unit == "GB":
        ax.plot(
            paper_ks, [PAPER_E2E_GB[k] for k in paper_ks], color="tab:red", label="paper: end-to-end", **paper
        )
        ax.plot(
            paper_ks, [PAPER_GREEDY_GB[k] for k in paper_ks], color="tab:blue", label="paper: greedy", **paper
        )
    ax.set_xlabel("number of modules K")
    ax.set_ylabel(f"peak memory of one training step ({unit})")
    ax.set_title(title or "GHVAE training memory: end-to-end vs greedy", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")

    for name, label in (("greedy", "ours: greedy"), (None, "ours: best greedy variant")):
        points = []
        for r in rows:
            other = name if name in r.profiles else r.best_greedy() if name is None else None
            if "e2e" in r.profiles and other is not None:
                points.append((r.modules, saved_pct(r.peak("e2e"), r.peak(other))))
        if points:
            x, y = zip(*points, strict=True)
            style = styles["greedy"] if name else styles["greedy_all"]
            right.plot(x, y, label=label, **style)
    if paper_ks:
        right.plot(paper_ks, [PAPER_SAVED_PCT[k] for k in paper_ks], color="tab:blue", label="paper", **paper)
    right.set_xlabel("number of modules K")
    right.set_ylabel("memory saved, % of greedy: (e2e - greedy) / greedy")
    right.legend(fontsize=7, loc="upper left")
    for axis in (ax, right):
        axis.set_xticks(ks)
        axis.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
