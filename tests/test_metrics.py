"""Video metrics: PSNR/SSIM against their definitions, best-of-N, the optional metrics' availability
messages, FVD's plumbing through a stand-in I3D, and `ghvae eval video` end to end on a tiny model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ghvae import metrics
from ghvae.errors import GhvaeError


def test_psnr_matches_its_definition_and_caps_identical_frames() -> None:
    from skimage.metrics import peak_signal_noise_ratio

    rng = np.random.default_rng(0)
    truth = torch.from_numpy(rng.uniform(0.2, 0.8, (3, 16, 16)))
    noisy = truth + 0.05 * torch.from_numpy(rng.standard_normal((3, 16, 16)))
    mse = float(((noisy.clamp(0, 1) - truth) ** 2).mean())
    assert metrics.psnr(noisy, truth) == pytest.approx(10 * np.log10(1 / mse), rel=1e-6)
    reference = peak_signal_noise_ratio(truth.numpy(), noisy.clamp(0, 1).numpy(), data_range=1.0)
    assert metrics.psnr(noisy, truth) == pytest.approx(reference, rel=1e-9)
    # identical frames and frames closer than the cap both score the cap, which a model can reach
    assert metrics.psnr(truth, truth) == metrics.PSNR_CAP_DB == 40.0
    assert metrics.psnr(truth + 0.005, truth) == 40.0 and metrics.psnr(truth + 0.011, truth) < 40.0
    assert metrics.psnr(truth + 0.2, truth) < metrics.psnr(noisy, truth)


def test_ssim_is_one_for_identical_frames_and_falls_with_distortion() -> None:
    rng = np.random.default_rng(1)
    truth = torch.from_numpy(rng.uniform(0, 1, (3, 32, 32))).float()
    slight = (truth + 0.05 * torch.randn(3, 32, 32, generator=torch.Generator().manual_seed(0))).clamp(0, 1)
    assert metrics.ssim(truth, truth) == pytest.approx(1.0)
    assert 0 < metrics.ssim(torch.full_like(truth, 0.5), truth) < metrics.ssim(slight, truth) < 1
    assert metrics.ssim(truth[:, :5, :5], truth[:, :5, :5]) == pytest.approx(
        1.0
    )  # small frames: smaller window
    with pytest.raises(GhvaeError, match=r"\[3, H, W\]"):
        metrics.ssim(truth[0], truth[0])


def test_best_of_samples_picks_the_sample_with_the_best_mean() -> None:
    scores = np.array([[20.0, 22.0], [25.0, 18.0], [21.0, 24.0]])
    assert metrics.best_of_samples(scores) == (22.5, pytest.approx([21.0, 24.0]))
    assert metrics.best_of_samples(scores, higher_is_better=False)[0] == 21.0
    truth = torch.rand(4, 3, 8, 8)
    samples = torch.stack([truth, (truth + 0.3).clamp(0, 1)])
    per_frame = metrics.frame_scores(samples, truth, "psnr")
    assert per_frame.shape == (2, 4) and (per_frame[0] > per_frame[1]).all()
    with pytest.raises(GhvaeError, match="do not line up"):
        metrics.frame_scores(samples[:, :3], truth)


def test_mean_and_stderr() -> None:
    mean, se = metrics.mean_and_stderr([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)
    assert metrics.mean_and_stderr([5.0]) == (5.0, 0.0)


def test_frechet_distance_of_gaussians() -> None:
    assert metrics.frechet_distance(np.zeros(3), np.eye(3), np.zeros(3), np.eye(3)) == pytest.approx(
        0, abs=1e-9
    )
    # 1-D: (mu1 - mu2)^2 + (s1 - s2)^2
    d = metrics.frechet_distance(np.array([1.0]), np.array([[4.0]]), np.array([3.0]), np.array([[1.0]]))
    assert d == pytest.approx(4.0 + 1.0)


def test_lpips_and_fvd_say_clearly_why_they_are_skipped(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    monkeypatch.delenv(metrics.I3D_ENV, raising=False)
    status = metrics.lpips_status()
    assert not status.available and "LPIPS skipped" in status.message
    assert ("lpips" in status.message and "install" in status.message) or str(tmp_path) in status.message
    fvd = metrics.fvd_status()
    assert not fvd.available and metrics.I3D_FILE in fvd.message and metrics.I3D_ENV in fvd.message
    with pytest.raises(GhvaeError, match="FVD skipped"):
        metrics.FVDMetric()


class StandInI3D(torch.nn.Module):
    """The reference I3D's call signature; features are per-clip channel means and temporal differences."""

    def forward(
        self, x: torch.Tensor, rescale: bool = False, resize: bool = False, return_features: bool = False
    ):
        assert (
            x.dim() == 5 and x.shape[1] == 3 and x.min() >= -1 and x.max() <= 1
        )  # [N, 3, T, H, W] in [-1, 1]
        means = x.mean(dim=(3, 4))  # [N, 3, T]
        return torch.cat([means.mean(2), (means[:, :, 1:] - means[:, :, :-1]).abs().mean(2)], 1)


def test_fvd_runs_through_a_torchscript_detector_found_by_its_environment_variable(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    path = tmp_path / "i3d.pt"
    torch.jit.script(StandInI3D()).save(str(path))
    monkeypatch.setenv(metrics.I3D_ENV, str(path))
    assert metrics.fvd_status().available
    fvd = metrics.FVDMetric(batch_size=3)
    g = torch.Generator().manual_seed(0)
    real = torch.rand(12, 6, 3, 8, 8, generator=g)
    same = metrics.FVDMetric.__call__(fvd, real, real)
    shifted = fvd(real, (real * 0.5).clamp(0, 1))
    assert same == pytest.approx(0.0, abs=1e-6) and shifted > 0.01
    with pytest.raises(GhvaeError, match="at least 2 videos"):
        fvd(real[:1], real[:1])


# -- end to end on a tiny model ---------------------------------------------------------------------
def test_video_evaluation_scores_best_of_n_and_writes_grids(tiny_checkpoint: Path, tmp_path: Path) -> None:
    from ghvae.checkpoint import load_model
    from ghvae.synthetic import SyntheticShapes
    from ghvae.video_eval import evaluate_video

    model, _ = load_model(tiny_checkpoint)
    data = SyntheticShapes(episodes=24, episode_length=10, resolution=32, context=2, horizon=4, split="val")
    calls = []
    predict = model.predict
    model.predict = lambda *a, **k: calls.append(a[2]) or predict(*a, **k)
    one = evaluate_video(model, data, context=2, samples=1, windows=6, seed=0, progress=False)
    many = evaluate_video(
        model, data, context=2, samples=4, windows=6, seed=0, progress=False,
        grid_path=tmp_path / "g.png", gif_path=tmp_path / "g.gif",
    )  # fmt: skip
    assert set(calls) == {1, 4}
    assert one["windows"] == many["windows"] == 6 and many["horizon"] == 4
    assert 5 < one["psnr"] < 60 and 0 < one["ssim"] <= 1 and one["psnr_stderr"] > 0
    assert len(many["psnr_per_step"]) == 4
    # best of 4 is at least as good as a single sample, in expectation and here by a margin
    assert many["psnr"] > one["psnr"] - 0.5 and many["ssim"] >= one["ssim"] - 0.01
    assert (tmp_path / "g.png").stat().st_size > 0 and (tmp_path / "g.gif").stat().st_size > 0
    assert many["lpips"] is None and any("LPIPS" in m for m in many["messages"])
    assert (
        any("no simulator truth" in m for m in many["messages"]) and many["action_sensitivity_truth"] is None
    )
    again = evaluate_video(model, data, context=2, samples=4, windows=6, seed=0, progress=False)
    assert again["psnr"] == many["psnr"] and again["ssim"] == many["ssim"]


class _Windows:
    """Hand-made windows: frames [L, 3, H, W] uint8 and actions [L-1, A]."""

    def __init__(self, frames: list[np.ndarray], actions: list[np.ndarray]) -> None:
        self.frames, self.actions = frames, actions

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {
            "frames": torch.from_numpy(self.frames[i]),
            "actions": torch.from_numpy(self.actions[i]),
            "frame_index": torch.arange(self.frames[i].shape[0]),
        }


def test_copy_last_frame_baseline_matches_a_hand_computed_case(tiny_checkpoint: Path) -> None:
    from ghvae.checkpoint import load_model
    from ghvae.video_eval import evaluate_video

    model, _ = load_model(tiny_checkpoint)
    # one window of 4 grey frames (context 2): levels 100, 100, then 110 and 100 to predict
    levels = [100, 100, 110, 100]
    frames = np.stack([np.full((3, 32, 32), v, np.uint8) for v in levels])
    data = _Windows([frames], [np.zeros((3, 4), np.float32)])
    result = evaluate_video(
        model, data, context=2, samples=2, windows=None, lpips=False, fvd=False, progress=False
    )
    step_one = 10 * np.log10(1 / (10 / 255) ** 2)  # 28.13 dB; step two is an identical frame: the cap
    assert result["copy_last_psnr_per_step"] == pytest.approx([step_one, 40.0])
    assert result["copy_last_psnr"] == pytest.approx((step_one + 40.0) / 2)
    assert result["copy_last_ssim_per_step"][1] == pytest.approx(1.0) and result["copy_last_ssim"] < 1.0
    assert result["windows"] == 1 and result["psnr_cap_db"] == 40.0
    # every pixel changes at step one (10 levels > the threshold), none at step two: the split of SSIM
    assert result["moving_share"] == pytest.approx(0.5)
    assert result["copy_last_ssim_moving"] == pytest.approx(result["copy_last_ssim_per_step"][0])
    assert result["copy_last_ssim_static"] == pytest.approx(1.0)
    # the model's parts add up to its whole-frame SSIM (one window: the mean over windows is the window's)
    share = result["moving_share"]
    parts = share * result["ssim_moving"] + (1 - share) * result["ssim_static"]
    assert parts == pytest.approx(result["ssim"])


def test_ssim_map_averages_to_ssim_and_moving_pixels_mark_what_changed() -> None:
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    truth = torch.from_numpy(rng.uniform(0, 1, (2, 3, 20, 20)).astype(np.float32))
    reference = truth[0].clone()
    guess = (truth + 0.05 * torch.from_numpy(rng.standard_normal(truth.shape).astype(np.float32))).clamp(0, 1)
    hwc = lambda x: x.permute(1, 2, 0).double().numpy()  # noqa: E731
    skimage_ssim = structural_similarity(hwc(truth[1]), hwc(guess[1]), data_range=1.0, channel_axis=-1)
    assert metrics.ssim_map(guess[1], truth[1]).mean() == pytest.approx(skimage_ssim)
    truth[1] = reference  # the frame after: the same, but a square changes; a 1/255 flicker does not count
    truth[1, :, 5:9, 5:9] = 1 - truth[1, :, 5:9, 5:9]
    truth[1, :, 12:, 12:] += 1 / 255
    moving = metrics.moving_pixels(truth, reference)
    assert moving.shape == (2, 14, 14)  # cropped by the 7x7 window's border, as the SSIM map is
    # the square (rows and columns 5-8) and every pixel whose 7x7 window reaches it: 2-11, cropped by 3
    expected = np.zeros((14, 14), bool)
    expected[0:9, 0:9] = True
    assert not moving[0].any() and (moving[1] == expected).all()
    copied = reference.expand_as(truth)
    maps = metrics.ssim_maps(copied[None], truth)[0]
    moving_ssim, static_ssim = metrics.region_means(maps, moving)
    assert moving_ssim < 0.9 and static_ssim == pytest.approx(1.0, abs=1e-3)  # the flicker costs nothing
    share = moving.mean()
    whole = np.mean([metrics.ssim(copied[t], truth[t]) for t in range(2)])
    assert share * moving_ssim + (1 - share) * static_ssim == pytest.approx(whole)
    assert metrics.region_means(maps, np.zeros_like(moving)) == (None, pytest.approx(whole))


def test_action_sensitivity_is_zero_for_identical_actions_and_positive_for_a_model_that_uses_them() -> None:
    from ghvae.build import build_model
    from ghvae.config import load_model_config
    from ghvae.video_eval import evaluate_video

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (6, 3, 32, 32), dtype=np.uint8) for _ in range(4)]
    same = [np.tile(np.float32([0.5, -0.5, 0.2, 1.0]), (5, 1)) for _ in range(4)]
    varied = [rng.uniform(-1, 1, (5, 4)).astype(np.float32) for _ in range(4)]
    torch.manual_seed(0)
    model = build_model(load_model_config("tiny", {"decoder_actions": True}, num_modules=1)).eval()

    def sensitivity(actions: list[np.ndarray]) -> float:
        result = evaluate_video(
            model, _Windows(frames, actions), context=2, samples=2, windows=None, lpips=False, fvd=False,
            progress=False,
        )  # fmt: skip
        return result["action_sensitivity"]

    assert sensitivity(same) == 0.0  # the same noise and the same actions give the same rollout
    assert sensitivity(varied) > 1e-4


def test_eval_video_command_writes_the_result_json(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    from ghvae_cli.main import main

    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"final_model": str(tiny_checkpoint)}))
    out = tmp_path / "eval" / "video.json"
    code = main(
        ["eval", "video", str(run), "--dataset", "synthetic:episodes=24,episode_length=10", "--horizon", "4",
         "--samples", "2", "--windows", "4", "--json", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    stored = json.loads(out.read_text())
    assert stored["psnr"] == printed["psnr"] and stored["windows"] == 4 and stored["samples"] == 2
    assert Path(stored["grid"]).parent == out.parent and Path(stored["gif"]).is_file()
    assert main(["eval", "video", str(tmp_path), "--dataset", "synthetic"]) == 2
    assert "neither a checkpoint" in capsys.readouterr().err


def test_an_eval_video_job_scores_the_validation_split_its_stages_trained_beside(
    tiny_checkpoint: Path, tmp_path: Path
) -> None:
    """The job opens its windows from the stage's own data spec: a non-default validation share and split
    seed give that split's windows, not those of the defaults (which would hold training windows)."""
    from ghvae.synthetic import SyntheticShapes
    from ghvae_cli.main import main

    data = {"kind": "synthetic", "episodes": 8, "episode_length": 8, "resolution": 32, "context": 2,
            "horizon": 4, "seed": 3, "val_fraction": 0.5}  # fmt: skip
    job = tmp_path / "job.json"
    spec = {"checkpoint": str(tiny_checkpoint), "data": data, "samples": 1, "windows": 10_000}
    job.write_text(json.dumps({"kind": "eval-video", "spec": spec, "work_dir": str(tmp_path / "work")}))
    assert main(["run-job", "--job", str(job)]) == 0
    result = json.loads((tmp_path / "work" / "result.json").read_text())
    fields = {k: v for k, v in data.items() if k != "kind"}
    expected = len(SyntheticShapes(split="val", **fields))
    assert result["windows"] == expected
    assert expected != len(SyntheticShapes(split="val", **{**fields, "val_fraction": 0.1}))


def test_simulator_truth_replays_windows_and_the_stored_video_is_near_lossless(tmp_path: Path) -> None:
    from ghvae.build import build_model
    from ghvae.config import load_model_config
    from ghvae.data.collect import collect_dataset
    from ghvae.data.windows import WindowDataset
    from ghvae.video_eval import Replayer, evaluate_video

    root = tmp_path / "tabletop"
    collect_dataset("tabletop-push", root, episodes=3, steps=7, seed=0, resolution=32, progress=False)
    data = WindowDataset(root, split="all", resolution=32, context=2, horizon=4, progress=False)
    replayer, why = Replayer.open(data)
    assert replayer is not None, why
    item = data[2]
    # the replay of a window's own actions from its last context state gives back its recorded frames:
    # exact in the simulator, and the stored video is within 1/255 of what was rendered
    own = replayer.render(int(item["frame_index"][1]), item["actions"][1:].numpy())
    stored = item["frames"][2:].float() / 255
    assert (own - stored).abs().max() <= 1.5 / 255
    replayer.close()

    torch.manual_seed(0)
    model = build_model(load_model_config("tiny", {"decoder_actions": True}, num_modules=1)).eval()
    result = evaluate_video(
        model, data, context=2, samples=1, windows=6, lpips=False, fvd=False, progress=False
    )
    assert result["action_sensitivity_truth"] > 0.001  # other actions move the arm elsewhere
    assert result["action_sensitivity"] > 0 and result["counterfactual_psnr"] is not None
    assert result["counterfactual_copy_last_psnr"] > 10


def test_the_ssim_loss_is_the_ssim_the_evaluation_reports_and_has_gradients() -> None:
    from skimage.metrics import structural_similarity

    from ghvae.distributions import structural_dissimilarity

    rng = np.random.default_rng(1)
    truth = torch.from_numpy(rng.uniform(0, 1, (2, 3, 16, 16)).astype(np.float32))
    noise = torch.from_numpy(rng.standard_normal(truth.shape).astype(np.float32))
    guess = (truth + 0.1 * noise).clamp(0, 1).requires_grad_()
    hwc = lambda x: x.detach().permute(1, 2, 0).double().numpy()  # noqa: E731
    loss = structural_dissimilarity(guess, truth)
    for i in range(2):
        expected = structural_similarity(hwc(truth[i]), hwc(guess[i]), data_range=1.0, channel_axis=-1)
        assert 1 - loss[i].item() == pytest.approx(expected, abs=1e-5)
    assert structural_dissimilarity(truth, truth).abs().max() < 1e-6
    loss.sum().backward()
    step = (guess - 0.5 * guess.grad).detach()  # a small step down the gradient raises SSIM
    assert (structural_dissimilarity(step, truth) < loss.detach()).all()
