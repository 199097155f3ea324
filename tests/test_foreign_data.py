"""Other people's LeRobot datasets: the action width comes from the data, and lerobot reads ours quietly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.plan import PlanError, load_plan

REPO = Path(__file__).resolve().parents[1]


def plan_over(tmp: Path, root: Path, **model) -> Path:
    plan = {
        "name": "arm7",
        "dataset": {"root": str(root), "image_key": "observation.images.top", "resolution": 32},
        "model": {"preset": "tiny", "modules": 1, **model},
        "stages": {"steps": 2, "batch_size": 2, "checkpoint_every": 2, "log_every": 1},
        "report": False,
    }
    path = tmp / "arm7.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def test_a_plan_over_7d_actions_trains_without_overrides(foreign_dataset: Path, tmp_path: Path) -> None:
    from ghvae.train import StageConfig, train_stage
    from orchestrator.jobs import expand
    from orchestrator.scheduler import resolve

    _, [(_, plan)] = load_plan(plan_over(tmp_path, foreign_dataset))
    train = next(j for j in expand(plan) if j.id == "train-1")
    assert train.spec["model"]["action_dim"] == 7
    spec = resolve(train.spec, {})
    result = train_stage(
        StageConfig.from_dict({**spec, "output": str(tmp_path / "train-1"), "val_batches": 1})
    )
    assert result["steps"] == 2 and result["val_loss"] > 0
    _, [(_, same)] = load_plan(plan_over(tmp_path, foreign_dataset, overrides={"action_dim": 7}))
    assert next(j for j in expand(same) if j.id == "train-1").key == train.key  # saying it changes nothing


def test_an_explicit_action_dim_that_differs_from_the_data_is_refused_naming_both(
    foreign_dataset: Path, tmp_path: Path
) -> None:
    path = plan_over(tmp_path, foreign_dataset, overrides={"action_dim": 4})
    with pytest.raises(PlanError) as error:
        load_plan(path)
    message = str(error.value)
    assert str(path) in message and "action_dim is 4" in message and "are 7 wide" in message
    assert "\n" not in message


def test_lerobots_own_dataset_class_reads_our_data_without_a_torchcodec_traceback(tmp_path: Path) -> None:
    import numpy as np

    from ghvae.data.writer import LeRobotWriter, stack_frames

    root = tmp_path / "ours"
    video = {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    action = {"dtype": "float32", "shape": (4,), "names": None}
    with LeRobotWriter(
        root,
        features={"observation.images.cam": video, "action": action},
        fps=10,
        robot_type=None,
        check_existing=lambda meta, info: None,
        update_meta=lambda existing, first: {"source": "test"},
    ) as writer:
        frames = np.stack([np.full((32, 32, 3), 20 * t, np.uint8) for t in range(6)])
        columns = {"observation.images.cam": frames, "action": np.zeros((6, 4), np.float32)}
        writer.add_episode(stack_frames(columns), "test")
    script = (
        "import sys\n"
        "from ghvae.data.lerobot_compat import open_lerobot_dataset, video_backend\n"
        "dataset = open_lerobot_dataset(sys.argv[1])\n"
        "image = dataset[3]['observation.images.cam']\n"
        "print(video_backend(), dataset.num_frames, round(float(image.mean()) * 255))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(root)], cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    backend, frames_read, level = done.stdout.split()
    assert backend in ("pyav", "torchcodec") and frames_read == "6" and abs(int(level) - 60) <= 3
    assert "Traceback" not in done.stderr and "libtorchcodec" not in done.stderr, done.stderr[-3000:]
