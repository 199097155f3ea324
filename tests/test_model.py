"""The GHVAE model: greedy freezing, loss equivalences, gradients through frozen decoders, predict."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ghvae.config import load_model_config
from ghvae.errors import GhvaeError
from ghvae.model import GHVAE
from ghvae.svg import SVGPrime
from ghvae.video_model import StepOptions


def make_batch(
    batch: int = 2, length: int = 6, res: int = 32, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, length, 3, res, res, generator=g), torch.randn(batch, length - 1, 4, generator=g)


def tiny(k: int, **overrides) -> GHVAE:
    torch.manual_seed(0)
    return GHVAE(load_model_config("tiny", overrides, num_modules=k))


def test_shapes_halve_and_channels_grow() -> None:
    model = tiny(3)
    frames, _ = make_batch()
    hs = model.encode(frames[:, 0], 3)
    assert [tuple(h.shape[1:]) for h in hs] == [(8, 16, 16), (16, 8, 8), (32, 4, 4)]


def test_greedy_stage_gradients_reach_every_subnetwork_of_the_top_module_only() -> None:
    model = tiny(3)
    params = model.set_greedy_stage(3)
    assert {id(p) for p in params} == {id(p) for p in model.stack[2].parameters()}
    frames, actions = make_batch()
    model.loss(frames, actions, context=2).loss.backward()
    for j in (0, 1):
        assert all(p.grad is None for p in model.stack[j].parameters())
        assert not model.stack[j].training
    top = model.stack[2]
    for name, net in [
        ("encoder", top.encoder),
        ("decoder", top.decoder),
        ("prior", top.latent.prior_cell),
        ("posterior", top.latent.posterior),
        ("project", top.latent.project),
    ]:
        total = sum(p.grad.abs().sum().item() for p in net.parameters())
        assert total > 0, f"{name} of module 3 got no gradient"


def test_greedy_and_end_to_end_compute_the_same_loss() -> None:
    model = tiny(2)
    frames, actions = make_batch()
    model.set_greedy_stage(2)
    torch.manual_seed(7)
    greedy = model.loss(frames, actions, context=2).loss
    model.set_end_to_end()
    torch.manual_seed(7)
    e2e = model.loss(frames, actions, context=2).loss
    torch.testing.assert_close(greedy, e2e)


def test_end_to_end_excludes_unused_lower_latent_heads() -> None:
    model = tiny(2)
    params = {id(p) for p in model.set_end_to_end()}
    assert all(id(p) not in params for p in model.stack[0].latent.parameters())
    assert all(id(p) in params for p in model.stack[0].encoder.parameters())
    assert all(id(p) in params for p in model.stack[1].latent.parameters())


def test_precomputed_features_give_the_same_loss_and_need_no_frozen_encoder() -> None:
    model = tiny(3)
    model.set_greedy_stage(3)
    frames, actions = make_batch()
    with torch.no_grad():
        flat = model.encode(frames.flatten(0, 1), 2)
    features = [h.unflatten(0, frames.shape[:2]) for h in flat]
    torch.manual_seed(3)
    direct = model.loss(frames, actions, context=2)
    model.drop_unused(cached_levels=2)
    assert model.stack[0].encoder is None and model.stack[1].encoder is None
    torch.manual_seed(3)
    cached = model.loss(frames, actions, context=2, features=features)
    torch.testing.assert_close(direct.loss, cached.loss)
    with pytest.raises(RuntimeError, match="encoder 1 was dropped"):
        model.loss(frames, actions, context=2)


def test_memory_options_do_not_change_the_loss() -> None:
    model = tiny(2)
    model.set_greedy_stage(2)
    frames, actions = make_batch()
    torch.manual_seed(1)
    plain = model.loss(frames, actions, 2).loss
    torch.manual_seed(1)
    checkpointed = model.loss(
        frames, actions, 2, options=StepOptions(checkpoint_frozen_decoders=True, checkpoint_trainable=True)
    ).loss
    torch.testing.assert_close(plain, checkpointed)
    checkpointed.backward()
    assert model.stack[1].encoder.net[0].weight.grad.abs().sum() > 0


def test_uniform_prior_and_action_free_models() -> None:
    model = tiny(2, prior="uniform")
    assert model.stack[1].latent.prior_cell is None
    frames, actions = make_batch()
    assert torch.isfinite(model.loss(frames, actions, 2).loss)
    free = tiny(2, action_dim=0)
    out = free.predict(frames[:, :2], None, num_samples=2, horizon=3)
    assert out.shape == (2, 2, 3, 3, 32, 32)
    assert torch.isfinite(free.loss(frames, None, 2).loss)


def test_predict_shapes_range_diversity_and_seed() -> None:
    model = tiny(2).eval()
    frames, actions = make_batch(batch=3)
    out = model.predict(
        frames[:, :2], actions[:, 1:], num_samples=4, generator=torch.Generator().manual_seed(5)
    )
    assert out.shape == (3, 4, 4, 3, 32, 32)
    assert out.min() >= 0 and out.max() <= 1
    assert (out[:, 0] - out[:, 1]).abs().max() > 1e-4, "samples should differ"
    again = model.predict(
        frames[:, :2], actions[:, 1:], num_samples=4, generator=torch.Generator().manual_seed(5)
    )
    torch.testing.assert_close(out, again, rtol=0, atol=0)


def test_predict_rejects_actions_of_the_wrong_width() -> None:
    model = tiny(1)
    frames, _ = make_batch()
    with pytest.raises(ValueError, match="width 3"):
        model.predict(frames[:, :2], torch.zeros(2, 3, 3))


def svg_tiny() -> SVGPrime:
    torch.manual_seed(0)
    config = dataclasses.replace(
        load_model_config("tiny", num_modules=1),
        kind="svg",
        svg={"downsamples": 2, "base_channels": 8, "lstm_channels": 16},
    )
    return SVGPrime(config)


def test_svg_baseline_trains_and_predicts_through_the_same_interface() -> None:
    model = svg_tiny()
    frames, actions = make_batch()
    out = model.loss(frames, actions, 2)
    out.loss.backward()
    assert all(p.grad is not None for p in model.encoder.parameters())
    pred = model.predict(
        frames[:, :2], actions[:, 1:], num_samples=2, generator=torch.Generator().manual_seed(0)
    )
    assert pred.shape == (2, 2, 4, 3, 32, 32)


def test_config_errors_name_the_field() -> None:
    with pytest.raises(GhvaeError, match="unknown preset"):
        load_model_config("huge")
    with pytest.raises(GhvaeError, match="K must be >= 1"):
        load_model_config("tiny", num_modules=0)
    with pytest.raises(GhvaeError, match="model.prior"):
        load_model_config("tiny", {"prior": "flat"})
    with pytest.raises(GhvaeError, match=r"modules\[0\]: unknown field"):
        from ghvae.config import ModelConfig

        ModelConfig.from_dict({"modules": [{"channels": 8, "width": 3}]})


def test_paper_preset_is_about_600m_parameters_in_balanced_modules() -> None:
    with torch.device("meta"):
        model = GHVAE(load_model_config("paper"))
    counts = [sum(p.numel() for p in m.parameters()) for m in model.stack]
    assert 500e6 < sum(counts) < 700e6
    assert max(counts) / min(counts) < 1.5, counts


def test_every_preset_builds_and_scores_a_window() -> None:
    from ghvae.build import build_model
    from ghvae.config import PRESETS

    for name in PRESETS:
        config = load_model_config(name)
        if name == "paper":
            continue  # 635 M parameters: profiled under FakeTensorMode in test_memory instead
        model = build_model(config)
        res = config.resolution
        frames = torch.rand(1, 4, 3, res, res)
        assert torch.isfinite(model.loss(frames, torch.zeros(1, 3, 4), context=2).loss), name


def test_warp_moves_pixels_by_the_flow_and_zero_flow_is_the_identity() -> None:
    from ghvae.model import warp

    frame = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    flow = torch.zeros(2, 2, 8, 8)
    assert torch.allclose(warp(frame, flow), frame, atol=1e-6)
    flow[:, 0], flow[:, 1] = 1.0, -2.0  # sample one pixel to the right and two up
    assert torch.allclose(warp(frame, flow)[..., 2:, :-1], frame[..., :-2, 1:], atol=1e-6)


@pytest.mark.parametrize("output", ["composite", "warp"])
def test_a_new_model_with_a_pixel_path_starts_by_copying_its_input(output: str) -> None:
    frames, actions = make_batch(batch=1, length=4)

    def distance_from_copying(out: str) -> float:
        sample = tiny(1, output=out, decoder_actions=True).eval().predict(frames[:, :2], actions[:, 1:], 1)
        return float((sample[:, 0] - frames[:, 1:2]).abs().mean())

    # the mask starts at 0.95 on x_t: a few hundredths from copying; the paper's direct output is not
    assert distance_from_copying(output) < 0.05 < 0.15 < distance_from_copying("direct")


def test_rollout_loss_continues_from_its_own_predictions() -> None:
    frames, actions = make_batch(length=5)
    model = tiny(2, output="warp", decoder_actions=True, prior_state=True)
    model.set_end_to_end()

    def loss(length: int, rollout: bool) -> torch.Tensor:
        torch.manual_seed(3)
        return model.loss(frames[:, :length], actions[:, : length - 1], context=2, rollout=rollout).loss

    # one predicted step starts from the true frame either way; later steps differ
    assert torch.allclose(loss(3, True), loss(3, False))
    assert not torch.allclose(loss(5, True), loss(5, False))
    loss(5, True).backward()
    for k, module in enumerate(model.stack, start=1):
        assert sum(p.grad.abs().sum() for p in module.encoder.parameters()) > 0, f"encoder {k}"
    with pytest.raises(ValueError, match="cached features"):
        model.loss(frames, actions, 2, features=[torch.zeros(2, 5, 8, 16, 16)], rollout=True)


@pytest.mark.parametrize("kind", ["ghvae", "svg"])
def test_an_ssim_weight_adds_the_predictions_structural_dissimilarity_to_the_loss(kind: str) -> None:
    frames, actions = make_batch(length=5)
    model = tiny(1, output="warp", decoder_actions=True) if kind == "ghvae" else svg_tiny()
    model.set_stage(greedy=kind == "ghvae")

    def loss(weight: float) -> torch.Tensor:
        torch.manual_seed(3)  # the same posterior samples, so the same predictions
        return model.loss(frames, actions, context=2, ssim_weight=weight).loss

    extra = loss(1.0) - loss(0.0)
    # three predicted frames, each (1 - SSIM) in (0, 1) against random targets
    assert 0 < extra.item() < 3
    assert torch.allclose(loss(2.0) - loss(0.0), 2 * extra, rtol=1e-4)
