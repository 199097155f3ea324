"""Checkpoints: exact round trip, and errors that name the file or tensor at fault."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ghvae.checkpoint import load_model, load_optimizer, load_weights, save_checkpoint
from ghvae.config import load_model_config
from ghvae.errors import CheckpointError
from ghvae.model import GHVAE


def saved(tmp_path: Path, k: int = 2) -> tuple[GHVAE, Path]:
    torch.manual_seed(0)
    model = GHVAE(load_model_config("tiny", num_modules=k))
    model.actions.set_stats([0.1, 0.2, 0.3, 0.5], [1.0, 2.0, 3.0, 0.5])
    path = tmp_path / "ckpt"
    save_checkpoint(path, model, {"stage": k, "step": 7})
    return model, path


def test_round_trip_is_exact(tmp_path: Path) -> None:
    model, path = saved(tmp_path)
    loaded, manifest = load_model(path)
    assert manifest["info"] == {"stage": 2, "step": 7}
    reference = {k: v for k, v in model.state_dict().items() if not k.startswith("stack.0.latent")}
    state = loaded.state_dict()
    assert reference.keys() == state.keys()
    assert all(torch.equal(reference[k], state[k]) for k in reference)
    assert not list(tmp_path.glob(".ckpt.*")), "no temporary directory left behind"


def test_optimizer_state_round_trips(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = GHVAE(load_model_config("tiny", num_modules=1))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.loss(torch.rand(1, 4, 3, 32, 32), torch.zeros(1, 3, 4), 2).loss.backward()
    optimizer.step()
    save_checkpoint(tmp_path / "c", model, {"step": 1}, optimizer=optimizer)
    fresh = torch.optim.AdamW(model.parameters(), lr=1e-3)
    load_optimizer(tmp_path / "c", fresh)
    a, b = optimizer.state_dict(), fresh.state_dict()
    assert a["param_groups"][0]["lr"] == b["param_groups"][0]["lr"]
    for index, entry in a["state"].items():
        for key, value in entry.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(b["state"][index][key]))


def test_a_corrupted_file_is_named(tmp_path: Path) -> None:
    _, path = saved(tmp_path)
    file = path / "module_2.safetensors"
    data = bytearray(file.read_bytes())
    data[-5] ^= 0xFF
    file.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"module_2\.safetensors has sha256 .* corrupt"):
        load_model(path)


def test_a_shape_mismatch_names_the_tensor(tmp_path: Path) -> None:
    _, path = saved(tmp_path, k=1)
    other = GHVAE(load_model_config("tiny", {"modules": {1: {"channels": 12}}}, num_modules=1))
    with pytest.raises(
        CheckpointError, match=r"tensor 'encoder\.net\.0\.weight' has shape \[8, 3, 4, 4\].*\[12, 3, 4, 4\]"
    ):
        load_weights(path, other)


def test_a_missing_manifest_or_file_is_explained(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        load_model(tmp_path)
    _, path = saved(tmp_path)
    (path / "module_1.safetensors").unlink()
    with pytest.raises(CheckpointError, match="module_1.safetensors is missing"):
        load_model(path)


def test_a_manifest_that_is_not_json_is_explained(tmp_path: Path) -> None:
    _, path = saved(tmp_path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_model(path)
    (path / "manifest.json").write_text(json.dumps({"format": "pickle"}))
    with pytest.raises(CheckpointError, match="format 'pickle'"):
        load_model(path)


def test_an_in_stage_checkpoint_loads_like_a_stages_model_and_fine_tunes(
    tmp_path: Path, synthetic_data: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    import ghvae.train
    from ghvae.train import StageConfig, train_stage

    def stage(name: str, k: int, mode: str = "greedy", **fields) -> StageConfig:
        model = load_model_config("tiny", num_modules=k).to_dict()
        return StageConfig(
            output=str(tmp_path / name),
            model=model,
            data=synthetic_data,
            mode=mode,
            batch_size=4,
            val_batches=1,
            **fields,
        )

    first = train_stage(stage("s1", 1, steps=2))

    class Interrupted(Exception):
        pass

    def interrupted(*args, **kwargs):
        raise Interrupted  # the stage dies after its loop: its step checkpoints stay on disk

    with monkeypatch.context() as patch:
        patch.setattr(ghvae.train, "evaluate", interrupted)
        with pytest.raises(Interrupted):
            train_stage(stage("s2", 2, steps=4, checkpoint_every=2, init=first["model"]))
    step = tmp_path / "s2/checkpoints/step-00000002"
    model, manifest = load_model(step)
    assert model.num_modules == 2 and manifest["info"]["step"] == 2
    frozen = tmp_path / "s1/model/module_1.safetensors"
    assert (step / "module_1.safetensors").read_bytes() == frozen.read_bytes()
    torch.testing.assert_close(model.actions.mean, load_model(first["model"])[0].actions.mean)
    tuned = train_stage(stage("ft", 2, mode="e2e", steps=2, init=str(step)))
    assert tuned["val_loss"] > 0 and load_model(tmp_path / "ft/model")[0].num_modules == 2
