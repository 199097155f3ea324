"""One stage of training: greedy freezing on disk, resume after a kill, cancel, NaN, DDP."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from ghvae.checkpoint import load_model, load_weights
from ghvae.config import load_model_config
from ghvae.errors import GhvaeError, NonFiniteLossError
from ghvae.model import GHVAE
from ghvae.train import StageConfig, prepare_stage_model, train_stage, update_average, use_average

REPO = Path(__file__).resolve().parents[1]


def stage(tmp: Path, name: str, k: int, data: dict, **fields) -> StageConfig:
    fields.setdefault("steps", 20)
    fields.setdefault("batch_size", 4)
    fields.setdefault("lr", 3e-3)
    return StageConfig(
        output=str(tmp / name), model=load_model_config("tiny", num_modules=k).to_dict(), data=data, **fields
    )


def metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


def test_two_greedy_stages_learn_and_keep_module_one_bit_identical(
    tmp_path: Path, synthetic_data: dict
) -> None:
    first = train_stage(stage(tmp_path, "s1", 1, synthetic_data, steps=80, log_every=5))
    losses = [m["loss"] for m in metrics(tmp_path / "s1")]
    assert sum(losses[-3:]) / 3 < 0.5 * sum(losses[:3]) / 3, losses
    second = train_stage(stage(tmp_path, "s2", 2, synthetic_data, init=first["model"], steps=30))
    assert second["stage"] == 2 and second["val_loss"] > 0
    before = load_file(tmp_path / "s1/model/module_1.safetensors")
    after = load_file(tmp_path / "s2/model/module_1.safetensors")
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not torch.equal(
        load_file(tmp_path / "s2/model/module_2.safetensors")["encoder.net.0.weight"],
        GHVAE(load_model_config("tiny", num_modules=2)).stack[1].encoder.net[0].weight.detach(),
    )
    model, manifest = load_model(tmp_path / "s2/model")
    assert manifest["info"]["stage"] == 2 and model.num_modules == 2


def test_the_stage_optimizer_holds_module_k_only(tmp_path: Path, synthetic_data: dict) -> None:
    first = train_stage(stage(tmp_path, "s1", 1, synthetic_data, steps=2))
    model, params, trained, _ = prepare_stage_model(
        stage(tmp_path, "s2", 2, synthetic_data, init=first["model"])
    )
    assert trained == ["module_2"]
    assert {id(p) for p in params} == {id(p) for p in model.stack[1].parameters()}
    assert all(not p.requires_grad for p in model.stack[0].parameters())
    assert model.stack[0].latent is None  # module 1's latent head is unused once module 2 is on top


def test_greedy_stage_above_one_needs_its_init(tmp_path: Path, synthetic_data: dict) -> None:
    with pytest.raises(GhvaeError, match="needs `init`"):
        prepare_stage_model(stage(tmp_path, "s2", 2, synthetic_data))


def test_end_to_end_fine_tuning_starts_from_the_greedy_weights(tmp_path: Path, synthetic_data: dict) -> None:
    s1 = train_stage(stage(tmp_path, "s1", 1, synthetic_data, steps=10))
    s2 = train_stage(stage(tmp_path, "s2", 2, synthetic_data, init=s1["model"], steps=10))
    config = stage(tmp_path, "ft", 2, synthetic_data, init=s2["model"], mode="e2e", steps=0)
    model, params, _, _ = prepare_stage_model(config)
    assert {id(p) for p in params} >= {id(p) for p in model.stack[0].parameters()}
    reference = load_file(tmp_path / "s2/model/module_1.safetensors")
    torch.testing.assert_close(
        model.stack[0].encoder.net[0].weight.detach(), reference["encoder.net.0.weight"]
    )
    tuned = train_stage(stage(tmp_path, "ft", 2, synthetic_data, init=s2["model"], mode="e2e", steps=10))
    changed = load_file(Path(tuned["model"]) / "module_1.safetensors")["encoder.net.0.weight"]
    assert not torch.equal(changed, reference["encoder.net.0.weight"])


def test_a_finished_stage_is_reported_not_redone(tmp_path: Path, synthetic_data: dict) -> None:
    result = train_stage(stage(tmp_path, "s1", 1, synthetic_data, steps=3))
    stamp = (tmp_path / "s1/model/manifest.json").stat().st_mtime_ns
    again = train_stage(stage(tmp_path, "s1", 1, synthetic_data, steps=3))
    assert again == result and (tmp_path / "s1/model/manifest.json").stat().st_mtime_ns == stamp


def run_stage_process(config: StageConfig, tmp: Path) -> subprocess.Popen:
    path = tmp / f"{Path(config.output).name}.yaml"
    path.write_text(yaml.safe_dump(config.__dict__))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "ghvae_cli.main", "train-stage", "--config", str(path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert process.poll() is None, process.communicate()
        assert time.time() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def test_a_killed_stage_resumes_to_the_same_weights(tmp_path: Path, synthetic_data: dict) -> None:
    """With a weight average too: the in-stage checkpoints must carry it, or the resumed one would differ."""
    fields = dict(steps=40, checkpoint_every=10, log_every=5, ema_decay=0.9)
    reference = train_stage(stage(tmp_path, "reference", 1, synthetic_data, **fields))
    process = run_stage_process(stage(tmp_path, "killed", 1, synthetic_data, **fields), tmp_path)
    wait_for(tmp_path / "killed/checkpoints/step-00000010/manifest.json", process)
    process.send_signal(signal.SIGKILL)
    process.communicate()
    assert not (tmp_path / "killed/result.json").exists()
    resumed = train_stage(stage(tmp_path, "killed", 1, synthetic_data, **fields))
    assert resumed["resumed_from_step"] >= 10
    a = load_file(Path(reference["model"]) / "module_1.safetensors")
    b = load_file(Path(resumed["model"]) / "module_1.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [m["step"] for m in metrics(tmp_path / "killed")]
    assert steps == sorted(set(steps)) and steps[-1] == 40


def test_the_weight_average_is_the_bias_corrected_exponential_average_of_the_steps() -> None:
    weight = torch.nn.Parameter(torch.zeros(2))
    optimizer = torch.optim.AdamW([weight], lr=0.1)
    for value in (1.0, 2.0, 4.0):
        weight.data.fill_(value)  # as if the optimizer had stepped there
        update_average(optimizer, [weight], decay=0.5)
    use_average(optimizer, [weight], decay=0.5)
    # weights 0.25, 0.5, 1 on 1, 2, 4 (each newer step counts twice the one before), normalised by 1.75
    torch.testing.assert_close(weight.data, torch.full((2,), (0.25 * 1 + 0.5 * 2 + 1 * 4) / 1.75))


def test_a_stage_with_a_weight_average_publishes_the_average_not_its_last_weights(
    tmp_path: Path, synthetic_data: dict
) -> None:
    plain = train_stage(stage(tmp_path, "plain", 1, synthetic_data, steps=6))
    averaged = train_stage(stage(tmp_path, "averaged", 1, synthetic_data, steps=6, ema_decay=0.5))
    assert averaged["train"] == plain["train"]  # the same steps: the average does not steer training
    a = load_file(Path(plain["model"]) / "module_1.safetensors")
    b = load_file(Path(averaged["model"]) / "module_1.safetensors")
    assert any(not torch.equal(a[k], b[k]) for k in a)
    assert averaged["val_loss"] != plain["val_loss"]


def test_sigterm_checkpoints_and_exits_cancelled(tmp_path: Path, synthetic_data: dict) -> None:
    config = stage(tmp_path, "cancel", 1, synthetic_data, steps=100000, checkpoint_every=100000, log_every=1)
    process = run_stage_process(config, tmp_path)
    wait_for(tmp_path / "cancel/metrics.jsonl", process)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 3, err
    saved = list((tmp_path / "cancel/checkpoints").iterdir())
    assert len(saved) == 1 and saved[0].name.startswith("step-")


def test_a_nan_loss_stops_with_a_clear_error_and_keeps_the_last_checkpoint(
    tmp_path: Path, synthetic_data: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = GHVAE.loss
    calls = {"n": 0}

    def poisoned(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 8:
            out.loss = out.loss * float("nan")
        return out

    monkeypatch.setattr(GHVAE, "loss", poisoned)
    with pytest.raises(NonFiniteLossError, match="at step 8; last good checkpoint: .*step-00000005"):
        train_stage(stage(tmp_path, "nan", 1, synthetic_data, steps=20, checkpoint_every=5))
    assert (tmp_path / "nan/checkpoints/step-00000005/manifest.json").is_file()
    assert not (tmp_path / "nan/result.json").exists()
    model = GHVAE(load_model_config("tiny", num_modules=1))
    model.drop_unused()
    load_weights(tmp_path / "nan/checkpoints/step-00000005", model, ["module_1"])


def test_ddp_two_processes_keep_identical_replicas(tmp_path: Path, synthetic_data: dict) -> None:
    config = stage(tmp_path, "ddp", 1, synthetic_data, steps=6, batch_size=2, device="cpu")
    path = tmp_path / "ddp.yaml"
    path.write_text(yaml.safe_dump(config.__dict__))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    done = subprocess.run(
        [*torchrun, "-m", "ghvae_cli.main", "train-stage", "--config", str(path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((tmp_path / "ddp/result.json").read_text())
    assert result["world_size"] == 2 and result["replicas_identical"] is True


def test_atomic_writes_get_the_mode_of_a_plain_file(tmp_path: Path) -> None:
    import os

    from safetensors.torch import save_file

    from ghvae.fileio import atomic_directory, atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        atomic_directory(tmp_path / "d", lambda d: (d / "f").write_text("y"))
        atomic_directory(tmp_path / "w", lambda d: save_file({"x": torch.zeros(2)}, str(d / "x.safetensors")))
        os.umask(0o077)
        atomic_write_text(tmp_path / "private.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "d/f").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "w/x.safetensors").stat().st_mode & 0o777 == 0o644  # save_file alone makes 0600
    assert (tmp_path / "private.txt").stat().st_mode & 0o777 == 0o600


def test_a_json_stage_config_reads_numbers_as_json_does(
    tmp_path: Path, synthetic_data: dict, capsys: pytest.CaptureFixture
) -> None:
    """`json.dumps` writes 1e-5 as `1e-05`, which YAML 1.1 reads as text: a *.json config is read as JSON."""
    from ghvae_cli.main import main

    config = stage(tmp_path, "s1", 1, synthetic_data, steps=2).__dict__
    config["model"] = {**config["model"], "beta": 1e-5}
    path = tmp_path / "stage.json"
    path.write_text(json.dumps(config))
    assert '"beta": 1e-05' in path.read_text()
    assert main(["train-stage", "--config", str(path)]) == 0
    result = json.loads((tmp_path / "s1/result.json").read_text())
    assert result["steps"] == 2
    assert json.loads((tmp_path / "s1/model/manifest.json").read_text())["config"]["beta"] == 1e-5

    (tmp_path / "broken.json").write_text(path.read_text()[:-5])
    assert main(["train-stage", "--config", str(tmp_path / "broken.json")]) == 2
    assert "broken.json: not valid JSON" in capsys.readouterr().err
    assert main(["train-stage", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml: cannot read it (No such file or directory)" in capsys.readouterr().err
