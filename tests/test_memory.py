"""The memory profiler: the tracker by hand, estimate vs measure, greedy breakdowns, the CLI, runs."""

from __future__ import annotations

import json
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import yaml
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode

from ghvae.config import load_model_config
from ghvae.errors import GhvaeError
from ghvae.precision import autocast_dtype
from ghvae.train import StageConfig, train_stage
from ghvae_cli.main import main
from profiling.report import PAPER_SAVED_PCT, build_rows, saved_pct
from profiling.step import Conditions, profile_step
from profiling.tracker import StorageTracker, saved_tensor_tagger, tag_all

F32 = 4
TINY = Conditions(batch_size=2, context=2, horizon=3)


def _mlp(dims: tuple[int, ...]) -> nn.Sequential:
    return nn.Sequential(*[nn.Linear(a, b) for a, b in zip(dims, dims[1:], strict=False)])


@pytest.mark.parametrize("fake", [False, True], ids=["real", "fake"])
def test_tracker_peak_of_linear_layers_equals_the_hand_computation(fake: bool) -> None:
    batch, dims = 8, (32, 64, 128, 16)
    with ExitStack() as stack:
        if fake:
            stack.enter_context(FakeTensorMode())
        net, x = _mlp(dims), torch.randn(batch, dims[0])
        params = sum(p.numel() for p in net.parameters()) * F32
        x_bytes = x.numel() * F32
        a1, a2, a3 = (batch * d * F32 for d in dims[1:])

        # Inference: a layer's output is allocated while its input is alive, and x is held by the caller.
        tracker = StorageTracker()
        with tracker, torch.no_grad():
            tag_all(tracker, net.parameters(), "params_trainable")
            tracker.track(x, "inputs")
            y = net(x)
        assert tracker.peak.bytes == params + x_bytes + max(a1, a1 + a2, a2 + a3)
        assert tracker.current == params + x_bytes + a3  # y stays, a1 and a2 were freed
        del y

        # A training step as stage_step runs it: last step's gradients live through the forward pass.
        for p in net.parameters():
            p.grad = torch.zeros_like(p)
        tracker = StorageTracker()
        with tracker:
            tag_all(tracker, net.parameters(), "params_trainable")
            tag_all(tracker, (p.grad for p in net.parameters()), "gradients")
            tracker.track(x, "inputs")
            tracker.phase = "forward"
            with saved_tensor_tagger(tracker):
                loss = net(x).sum()
                net.zero_grad(set_to_none=True)
                loss.backward()
        # Peak: the scalar loss is allocated while the last output is alive; layers 2 and 3 saved their inputs.
        assert tracker.peak.bytes == 2 * params + x_bytes + a1 + a2 + a3 + F32
        assert tracker.peak.phase == "forward"
        assert tracker.breakdown() == {
            "params_trainable": params,
            "params_frozen": 0,
            "gradients": params,
            "optimizer": 0,
            "inputs": x_bytes,
            "activations": a1 + a2,
            "temporaries": a3 + F32,
        }


@pytest.mark.parametrize("variant", ["e2e", "greedy", "greedy_all"])
def test_estimate_equals_the_tracked_real_step_on_cpu(variant: str) -> None:
    config = load_model_config("tiny", num_modules=3)
    estimate = profile_step(config, variant, TINY, "estimate")
    measure = profile_step(config, variant, TINY, "tracked")
    assert measure.source == estimate.source == "storage_tracker"
    assert estimate.peak_bytes > 1e6
    assert abs(estimate.peak_bytes - measure.peak_bytes) <= 0.02 * measure.peak_bytes
    for name, value in measure.breakdown.items():
        assert abs(estimate.breakdown[name] - value) <= 0.02 * measure.peak_bytes, name
    # The cheap warm-up (zero gradients, one optimizer step) leaves what a real first step leaves.
    real_first_step = profile_step(config, variant, TINY, "estimate", real_warmup=True)
    assert real_first_step.peak_bytes == estimate.peak_bytes
    assert real_first_step.breakdown == estimate.breakdown


def test_greedy_peak_holds_no_gradients_or_optimizer_state_for_frozen_modules() -> None:
    config = load_model_config("tiny", num_modules=3)
    greedy = profile_step(config, "greedy", TINY)
    e2e = profile_step(config, "e2e", TINY)
    trainable = greedy.trainable_param_bytes
    assert greedy.frozen_grad_bytes == greedy.frozen_optimizer_bytes == 0
    assert greedy.breakdown["params_trainable"] == trainable
    buffers = 2 * 4 * F32  # the action normalisation's mean and std, which take no gradient either
    assert greedy.breakdown["params_frozen"] == greedy.frozen_param_bytes + buffers > buffers
    # Gradients are freed before the forward pass, so whatever gradients are alive at the peak are module 3's.
    assert greedy.breakdown["gradients"] <= trainable
    steps = greedy.extra["trainable_tensors"] * F32  # AdamW's step counters, one float each
    assert greedy.breakdown["optimizer"] == 2 * trainable + steps
    assert trainable < e2e.trainable_param_bytes
    assert e2e.breakdown["gradients"] <= e2e.trainable_param_bytes == e2e.breakdown["params_trainable"]
    assert e2e.breakdown["params_frozen"] == buffers
    assert greedy.peak_bytes < e2e.peak_bytes


def test_feature_cache_drops_the_frozen_encoders_and_bf16_halves_the_frozen_bytes() -> None:
    config = load_model_config("tiny", num_modules=3)
    greedy = profile_step(config, "greedy", TINY)
    cached = profile_step(config, "greedy_cache", TINY)
    bf16 = profile_step(config, "greedy_bf16", TINY)
    assert cached.params < greedy.params
    assert cached.breakdown["params_frozen"] < greedy.breakdown["params_frozen"]
    assert cached.breakdown["inputs"] > greedy.breakdown["inputs"]  # the features of levels 1 and 2
    assert abs(2 * bf16.frozen_param_bytes - greedy.frozen_param_bytes) <= 64  # buffers stay fp32


def test_paper_preset_saves_at_least_the_papers_share() -> None:
    configs = {k: load_model_config("paper", num_modules=k) for k in (2, 6)}
    rows = build_rows(configs, ["e2e", "greedy", "greedy_all"], jobs=1)
    for row in rows:
        assert saved_pct(row.peak("e2e"), row.peak("greedy")) >= PAPER_SAVED_PCT[row.modules]
    six = rows[-1]
    assert 550e6 < six.params < 650e6
    assert saved_pct(six.peak("e2e"), six.peak("greedy_all")) >= 80.0
    assert six.peak("e2e") > 8e9  # the profiled model is the real one, yet nothing was allocated


def test_cli_json_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plot = tmp_path / "memory.png"
    argv = ["memory", "--preset", "tiny", "--modules", "1-2", "--resolution", "32", "--horizon", "3"]
    assert main([*argv, "--json", "--jobs", "1", "--plot", str(plot)]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["modules"] for r in rows] == [1, 2]
    for row in rows:
        for key in ("params", "e2e_gb", "greedy_gb", "saved_pct", "e2e_breakdown_gb", "greedy_breakdown_gb"):
            assert key in row
        assert set(row["variants"]) == {
            "e2e",
            "e2e_ckpt",
            "greedy",
            "greedy_cache",
            "greedy_bf16",
            "greedy_ckpt",
            "greedy_all",
        }
        assert row["paper"]["saved_pct"] == PAPER_SAVED_PCT[row["modules"]]
    assert rows[0]["saved_pct"] == 0.0 and rows[0]["variants"]["greedy_all"]["same_as"] == "e2e"
    assert rows[1]["greedy_gb"] < rows[1]["e2e_gb"]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*argv, "--variants", "e2e,greedy", "--jobs", "1"]) == 0
    text = capsys.readouterr().out
    assert "paper e2e" in text and "where the bytes go" in text and "forward" in text


def test_cli_profiles_a_rollout_step_without_the_cache_variants(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["memory", "--preset", "tiny", "--modules", "2", "--resolution", "32", "--horizon", "3"]
    assert main([*argv, "--rollout", "--ssim-weight", "0.1", "--json", "--jobs", "1"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["rollout"] is True and row["ssim_weight"] == 0.1
    assert set(row["variants"]) == {"e2e", "e2e_ckpt", "greedy", "greedy_bf16", "greedy_ckpt"}
    config = load_model_config("tiny", {"resolution": 32}).truncated(2)
    trained = Conditions(horizon=3, rollout=True, ssim_weight=0.1)
    assert row["e2e_gb"] == profile_step(config, "e2e", trained).peak_bytes / 1e9
    assert row["e2e_gb"] > profile_step(config, "e2e", Conditions(horizon=3)).peak_bytes / 1e9


def test_a_weight_average_costs_one_more_copy_of_the_trainable_weights_in_optimizer_state() -> None:
    config = load_model_config("tiny", num_modules=2)
    plain = profile_step(config, "greedy", TINY)
    averaged = profile_step(config, "greedy", replace(TINY, ema_decay=0.99))
    assert averaged.breakdown["optimizer"] - plain.breakdown["optimizer"] == plain.trainable_param_bytes
    assert averaged.frozen_optimizer_bytes == 0  # frozen modules are not averaged


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--preset", "huge"], "unknown preset"),
        (["--preset", "tiny", "--modules", "0-3"], "outside 1..4"),
        (["--preset", "paper", "--modules", "7"], "outside 1..6"),
        (["--preset", "tiny", "--modules", "3-1"], "backwards"),
        (["--preset", "tiny", "--modules", "one"], "expected K"),
        (["--preset", "tiny", "--variants", "greedy,fast"], "unknown variant"),
        (["--preset", "tiny", "--batch", "0"], "batch size"),
        (["no/such/plan.yaml"], "no such plan"),
        (["--preset", "tiny", "--rollout", "--variants", "greedy_cache"], "features of true frames"),
        (["--preset", "tiny", "--ssim-weight", "-1"], "SSIM weight must be >= 0"),
        (["--preset", "tiny", "--ema-decay", "1"], "weight-average decay must be in [0, 1)"),
        (["--preset", "tiny", "--finetune"], "give a plan"),
    ],
)
def test_cli_refuses_bad_input(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["memory", *argv, "--jobs", "1"]) == 2
    assert message in capsys.readouterr().err


def test_cli_reads_a_plan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "plan.yaml"
    plan.write_text(
        yaml.safe_dump(
            {
                "name": "p",
                "dataset": {"synthetic": {"episodes": 4}, "resolution": 32, "context": 2, "horizon": 3},
                "model": {"preset": "tiny", "modules": 2, "overrides": {"beta": 0.01}},
                "stages": {"batch_size": 2, "steps": 5},
                "resources": {"backend": "local"},
            }
        )
    )
    assert main(["memory", str(plan), "--json", "--variants", "e2e,greedy", "--jobs", "1"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["modules"] for r in rows] == [1, 2]
    expected = profile_step(load_model_config("tiny", num_modules=2), "greedy", TINY)
    assert rows[1]["greedy_gb"] == expected.peak_bytes / 1e9  # batch 2, horizon 3, 32x32 from the plan


FINETUNE = {"rollout": True, "ssim_weight": 0.1, "ema_decay": 0.9}  # fields a profiled step must follow


def test_run_directory_sets_estimates_beside_measured_peaks(
    tmp_path: Path, synthetic_data: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    init = None
    # greedy stages 1 and 2, then end-to-end fine-tuning on the model's own rollouts with an SSIM term
    # and a weight average
    for name, k, training in (
        ("train-1", 1, {}),
        ("train-2", 2, {}),
        ("train-2-finetune", 2, {"mode": "e2e", **FINETUNE}),
    ):
        work = run / "work" / name
        config = StageConfig(
            output=str(work),
            model=load_model_config("tiny", num_modules=k).to_dict(),
            data=synthetic_data,
            init=init,
            steps=3,
            batch_size=3,
            val_batches=1,
            device="cpu",
            **training,
        )
        result = train_stage(config)
        init = result["model"]
        job = {"kind": "train", "spec": config.model_dump(), "work_dir": str(work)}
        (work / "job.json").write_text(json.dumps(job))
    (run / "work" / "prepare").mkdir()
    (run / "work" / "prepare" / "result.json").write_text(json.dumps({"windows": 10}))  # not a stage
    assert main(["memory", str(run), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["mode"], r["modules"], r["batch_size"]) for r in rows] == [
        ("greedy", 1, 3),
        ("greedy", 2, 3),
        ("e2e", 2, 3),
    ]
    for row in rows:
        assert row["process_peak_source"] == "process_rss" and row["measured_source"] == "process_rss_anon"
        assert 0 < row["estimate_gb"] < row["process_peak_gb"]  # RSS holds the interpreter and libraries too
        # Like with like: the steps' growth over the stage's own baseline after its first step.
        assert row["measured_growth_gb"] > 0 and row["estimate_growth_gb"] > 0
        print(row["estimate_over_measured"])
    stage_two = load_model_config("tiny", num_modules=2)
    conditions = Conditions(  # the precision the stage trained in: bf16 autocast where this CPU has it
        batch_size=3,
        context=synthetic_data["context"],
        horizon=synthetic_data["horizon"],
        autocast=autocast_dtype("cpu"),
    )
    assert rows[1]["estimate_gb"] == profile_step(stage_two, "greedy", conditions).peak_bytes / 1e9
    # the fine-tuning is estimated as it trained (a rollout step, its SSIM term and weight average), not as
    # a teacher-forced one
    teacher_forced = profile_step(stage_two, "e2e", conditions).peak_bytes / 1e9
    finetuned = profile_step(stage_two, "e2e", replace(conditions, **FINETUNE)).peak_bytes / 1e9
    assert rows[2]["estimate_gb"] == finetuned > teacher_forced
    assert main(["memory", str(run)]) == 0
    assert "est/meas" in capsys.readouterr().out


def test_peak_rss_sees_memory_no_tensor_storage_holds() -> None:
    """The independent measure counts a numpy buffer made in the region; the storage tracker cannot."""
    import numpy as np

    from ghvae.memory import PeakRss

    size = 200 * 2**20
    with StorageTracker():  # first use imports what the mode needs: not part of what is measured
        np.ones(2**18, dtype=np.uint8).sum() + torch.ones(2**18).sum()
    tracker = StorageTracker()
    with PeakRss() as region, tracker:
        small = torch.ones(2**18)  # 1 MiB the tracker does see
        buffer = np.ones(size, dtype=np.uint8)  # touched pages, outside torch's storages
        del buffer, small
    assert tracker.peak.bytes == 2**20
    assert size <= region.growth_bytes < size + 32 * 2**20


def test_measure_mode_sets_the_estimate_beside_a_fresh_process_measure(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["memory", "--preset", "tiny", "--modules", "1", "--variants", "e2e", "--mode", "measure"]
    assert main([*argv, "--device", "cpu", "--json"]) == 0
    variant = json.loads(capsys.readouterr().out)[0]["variants"]["e2e"]
    measured = variant["measured"]
    assert variant["measured_source"] == measured["source"] == "process_rss_anon"
    assert measured["setup_baseline_bytes"] > measured["import_baseline_bytes"] > 0
    assert measured["growth_bytes"] > 0 and measured["peak_bytes"] > measured["growth_bytes"]
    # the ratio comes from bytes, the GB figures are rounded for print
    assert variant["estimate_over_measured"] == pytest.approx(
        variant["peak_gb"] / variant["measured_gb"], rel=1e-3
    )
    assert variant["estimate_over_measured"] != 1.0  # not the tracker's own figure
    # measured with a 1 MiB mmap threshold, and again with the default allocator for what its heap keeps
    assert measured["malloc_mmap_threshold_bytes"] == 2**20
    default = measured["default_allocator"]
    assert default["peak_bytes"] > 0 and default["setup_baseline_bytes"] > 0
    assert measured["heap_retained_bytes"] == default["peak_bytes"] - measured["peak_bytes"]
    assert variant["heap_retained_gb"] == pytest.approx(measured["heap_retained_bytes"] / 1e9)
    assert main([*argv, "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "estimate vs independent measure" in out and "mmap threshold at 1 MiB" in out
    assert "retained" in out


@pytest.mark.parametrize("plan", sorted(Path("jobs").glob("*.yaml")), ids=lambda p: p.stem)
def test_memory_plan_profiles_what_the_orchestrator_trains(plan: Path) -> None:
    from ghvae.config import ModelConfig
    from ghvae_cli.cmd_memory import plan_target
    from orchestrator.jobs import expand
    from orchestrator.plan import load_plan, validate_plan_mapping

    raw, _ = load_plan(plan, on_disk=False)
    base = validate_plan_mapping({k: v for k, v in raw.items() if k != "sweep"}, str(plan))
    trained = [job.spec for job in expand(base) if job.kind == "train"]
    target = plan_target(plan)
    assert target.config == ModelConfig.from_dict(trained[-1]["model"])
    assert target.config.resolution == base.dataset.resolution
    assert target.conditions.batch_size == trained[-1]["batch_size"]
    assert (target.conditions.context, target.conditions.horizon) == (
        base.dataset.context,
        base.dataset.horizon,
    )
    assert target.sweep_ignored == bool(raw.get("sweep"))
    finetuned = [job.spec for job in expand(base) if job.kind == "finetune"]
    if not finetuned:
        with pytest.raises(GhvaeError, match="has no finetune section"):
            plan_target(plan, finetune=True)
        return
    target = plan_target(plan, finetune=True)  # the fine-tuning's training fields, not the stages'
    assert target.config == ModelConfig.from_dict(finetuned[-1]["model"])
    assert (target.conditions.batch_size, target.conditions.rollout) == (
        finetuned[-1]["batch_size"],
        finetuned[-1]["rollout"],
    )
    assert (target.conditions.ssim_weight, target.conditions.ema_decay) == (
        finetuned[-1]["ssim_weight"],
        finetuned[-1]["ema_decay"],
    )


def test_memory_plan_uses_the_orchestrator_defaults(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A plan without dataset.resolution or batch_size trains at 64x64, batch 8: it profiles so too."""
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"dataset": {"synthetic": {}}, "model": {"preset": "tiny", "modules": 1}}))
    assert main(["memory", str(plan), "--json", "--variants", "e2e", "--jobs", "1"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert (row["config"]["resolution"], row["batch_size"]) == (64, 8)


def test_the_printed_explanation_of_a_forward_peak_matches_what_stage_step_does() -> None:
    from ghvae.train import stage_step
    from profiling.report import format_breakdown
    from profiling.step import VARIANTS, build_stage, make_batch

    config = load_model_config("tiny", num_modules=2)
    torch.manual_seed(0)
    model, params, _ = build_stage(config, VARIANTS["greedy"])
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    batch = make_batch(config, TINY, 0)
    stage_step(model, optimizer, params, batch, context=TINY.context)
    assert all(p.grad is not None for p in params)  # what every later step starts with
    alive_at_forward = []
    loss = model.loss

    def watched(*args, **kwargs):
        alive_at_forward.append(sum(p.grad is not None for p in params))
        return loss(*args, **kwargs)

    model.loss = watched
    stage_step(model, optimizer, params, batch, context=TINY.context)
    assert alive_at_forward == [0]  # stage_step frees the gradients before the forward
    rows = build_rows({2: config}, ["greedy"], TINY)
    profile = rows[0].profiles["greedy"]
    assert profile.peak_phase == "forward" and profile.breakdown["gradients"] == 0
    text = format_breakdown(rows)
    assert "A peak in the forward pass holds no gradients (stage_step sets them to None before" in text
    assert "only after the forward" not in text
