"""Training windows over a LeRobot dataset: boundaries, shapes, stride, splits, statistics, cache, errors.

The dataset is written with lerobot's own writer (not ghvae's), so this is also "any LeRobot dataset".
Frame (episode e, index t) is a flat colour (R = 20 t + 10, G = 40 e + 20), which survives the lossy
video codec well enough to identify every decoded frame; action (e, t) = [e, t, e + t / 10].
"""

from __future__ import annotations

import hashlib
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from ghvae.data import frame_cache as frame_cache_module
from ghvae.data.windows import WindowDataset, split_episodes
from ghvae.errors import DataError

LENGTHS = [7, 3, 9, 6, 8]
# one worker for the whole file: its module fixture is built once
pytestmark = [
    pytest.mark.filterwarnings("ignore:.*shorter than a window"),
    pytest.mark.xdist_group("test_windows"),
]
VIDEO, STILL = "observation.images.cam", "observation.images.still"


def frame_rgb(episode: int, t: int, shape: tuple[int, int]) -> np.ndarray:
    image = np.zeros((*shape, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 20 * t + 10, 40 * episode + 20, 128
    return image


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ghvae.data.writer import _quiet_encoders

    _quiet_encoders()
    root = tmp_path_factory.mktemp("windows") / "toy"
    features = {
        VIDEO: {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        STILL: {"dtype": "image", "shape": (24, 24, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (3,), "names": ["episode", "t", "mix"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
    }
    dataset = LeRobotDataset.create(
        "test/toy", fps=10, features=features, root=root, video_backend="pyav", streaming_encoding=True
    )
    for e, length in enumerate(LENGTHS):
        for t in range(length):
            dataset.add_frame(
                {
                    VIDEO: frame_rgb(e, t, (48, 64)),
                    STILL: frame_rgb(e, t, (24, 24)),
                    "action": np.array([e, t, e + t / 10], np.float32),
                    "observation.state": np.array([t, -t], np.float32),
                    "task": "toy",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def episode_of(index: int) -> tuple[int, int]:
    starts = np.cumsum([0, *LENGTHS])
    e = int(np.searchsorted(starts, index, side="right") - 1)
    return e, index - int(starts[e])


def test_shapes_and_dtypes(dataset_root: Path) -> None:
    ds = WindowDataset(dataset_root, context=2, horizon=3, split="all", resolution=32, progress=False)
    item = ds[0]
    assert item["frames"].dtype == torch.uint8 and item["frames"].shape == (5, 3, 32, 32)
    assert item["actions"].dtype == torch.float32 and item["actions"].shape == (4, 3)
    assert item["frame_index"].dtype == torch.int64 and item["frame_index"].shape == (5,)
    assert ds.image_key == VIDEO and ds.action_dim == 3 and ds.num_frames == sum(LENGTHS)
    assert ds.episode_lengths == LENGTHS and ds.episode_min_length() == 3
    assert ds.frames_array().shape == (sum(LENGTHS), 3, 32, 32) and ds.frames_array().dtype == np.uint8
    # episode 1 (3 frames) cannot hold a 5-frame window
    assert len(ds) == sum(n - 4 for n in LENGTHS if n >= 5) and ds.skipped_episodes == [1]


def test_windows_never_cross_episodes_and_match_the_data(dataset_root: Path) -> None:
    with pytest.warns(
        UserWarning, match=r"1 of 5 episodes \(split 'all'\) .* shorter than a window of 5 frames"
    ):
        ds = WindowDataset(dataset_root, context=2, horizon=3, split="all", progress=False)
    frames = ds.frames_array()
    starts_seen = set()
    for i in range(len(ds)):
        item = ds[i]
        index = item["frame_index"].numpy()
        located = [episode_of(int(j)) for j in index]
        assert len({e for e, _ in located}) == 1, f"window {i} crosses an episode boundary"
        e = located[0][0]
        ts = [t for _, t in located]
        assert ts == list(range(ts[0], ts[0] + 5))
        starts_seen.add((e, ts[0]))
        expected = np.array([[e, t, e + t / 10] for t in ts[:-1]], np.float32)
        np.testing.assert_array_equal(item["actions"].numpy(), expected)  # action t: between t and t+1
        np.testing.assert_array_equal(item["frames"].numpy(), frames[index])
        for k, t in enumerate(ts):
            red, green = item["frames"][k, 0].float().mean(), item["frames"][k, 1].float().mean()
            assert abs(red - (20 * t + 10)) < 6 and abs(green - (40 * e + 20)) < 6
    assert starts_seen == {(e, s) for e, n in enumerate(LENGTHS) for s in range(n - 4)}


@pytest.mark.parametrize("key", [VIDEO, STILL])
def test_cached_loader_equals_uncached(dataset_root: Path, key: str) -> None:
    kwargs = {"image_key": key, "context": 1, "horizon": 3, "stride": 2, "split": "all", "progress": False}
    cached = WindowDataset(dataset_root, **kwargs)
    uncached = WindowDataset(dataset_root, cache=False, **kwargs)
    assert len(cached) == len(uncached) > 0
    for i in range(len(cached)):
        a, b = cached[i], uncached[i]
        for name in ("frames", "actions", "frame_index"):
            assert torch.equal(a[name], b[name]), (i, name)


def test_stride_reduces_actions(dataset_root: Path) -> None:
    last = WindowDataset(dataset_root, context=1, horizon=2, stride=2, split="all", progress=False)
    summed = WindowDataset(
        dataset_root, context=1, horizon=2, stride=2, split="all", action_reduce="sum", progress=False
    )
    assert last.fps == 5.0
    item = last[0]
    np.testing.assert_array_equal(item["frame_index"].numpy(), [0, 2, 4])
    np.testing.assert_allclose(item["actions"].numpy(), [[0, 1, 0.1], [0, 3, 0.3]])  # "last" (default here)
    np.testing.assert_allclose(summed[0]["actions"].numpy(), [[0, 1, 0.1], [0, 5, 0.5]], rtol=1e-6)
    with pytest.raises(DataError, match="action_reduce"):
        WindowDataset(dataset_root, stride=2, split="all", action_reduce="median", progress=False)


def test_splits_are_disjoint_and_stable(dataset_root: Path) -> None:
    train = WindowDataset(dataset_root, context=1, horizon=1, split="train", val_fraction=0.4, progress=False)
    val = WindowDataset(dataset_root, context=1, horizon=1, split="val", val_fraction=0.4, progress=False)
    assert train.episodes and val.episodes and not set(train.episodes) & set(val.episodes)
    assert sorted(train.episodes + val.episodes) == list(range(len(LENGTHS)))
    assert train.fingerprint == val.fingerprint  # one frames array for both splits
    assert train.action_stats() == val.action_stats()  # both use the training episodes
    small_train, small_val = split_episodes(list(range(10)), 0.3, 0)
    big_train, big_val = split_episodes(list(range(40)), 0.3, 0)
    assert set(small_val) <= set(big_val) and set(small_train) <= set(big_train)  # appends keep assignments
    assert split_episodes(list(range(10)), 0.3, 1) != (small_train, small_val)


def test_action_stats_are_over_training_transitions(dataset_root: Path) -> None:
    ds = WindowDataset(dataset_root, context=1, horizon=1, split="train", val_fraction=0.4, progress=False)
    rows = [[e, t, e + t / 10] for e in ds.episodes for t in range(LENGTHS[e] - 1)]
    used = np.array(rows, np.float32).astype(np.float64)
    stats = ds.action_stats()
    np.testing.assert_allclose(stats["mean"], used.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["std"], used.std(0), rtol=1e-6)


def test_action_free_windows(dataset_root: Path) -> None:
    ds = WindowDataset(dataset_root, action_key=None, context=2, horizon=2, split="all", progress=False)
    assert ds.action_dim == 0 and ds[0]["actions"].shape == (3, 0)
    assert ds.action_stats() == {"mean": [], "std": []}


def test_clear_errors(dataset_root: Path) -> None:
    common = {"split": "all", "progress": False}
    with pytest.raises(
        DataError, match=r"'observation.images.top' is not a feature .* it has: .*observation.images.cam"
    ):
        WindowDataset(dataset_root, image_key="observation.images.top", **common)
    with pytest.raises(DataError, match="'action' .* is float32 \\[3\\], not an image"):
        WindowDataset(dataset_root, image_key="action", **common)
    with pytest.raises(DataError, match="width 4 but .* has width 3"):
        WindowDataset(dataset_root, expected_action_dim=4, **common)
    with pytest.raises(DataError, match="action key 'act' is not a feature"):
        WindowDataset(dataset_root, action_key="act", **common)
    with pytest.raises(DataError, match="no episode .* holds a window of 20 frames"):
        WindowDataset(dataset_root, context=10, horizon=10, **common)
    with pytest.raises(DataError, match="context must be"):
        WindowDataset(dataset_root, context=0, **common)
    with pytest.raises(DataError, match="split 'val' .* is empty"):
        WindowDataset(dataset_root, split="val", val_fraction=0.0, progress=False)
    with pytest.raises(DataError, match="neither an existing dataset directory nor a Hub repo id"):
        WindowDataset("/no/such/dataset", **common)


def test_frame_cache_is_reused_and_rebuilt_when_corrupt(
    dataset_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache_dir = tmp_path / "cache"
    first = WindowDataset(
        dataset_root, cache_dir=cache_dir, split="all", context=1, horizon=1, progress=False
    )
    reference = np.array(first.frames_array())
    (directory,) = cache_dir.glob("frames-*")
    assert (directory / "manifest.json").is_file() and directory.name == f"frames-{first.fingerprint}"

    def no_decoding(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("a valid cache must not be decoded again")

    monkeypatch.setattr(frame_cache_module, "decode_all", no_decoding)
    again = WindowDataset(
        dataset_root, cache_dir=cache_dir, split="all", context=1, horizon=1, progress=False
    )
    np.testing.assert_array_equal(again.frames_array(), reference)
    monkeypatch.undo()

    frames_file = directory / "frames.u8"
    with open(frames_file, "r+b") as f:  # corrupt frame 0 (a sampled row)
        f.write(bytes(255 - b for b in f.read(64)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rebuilt = WindowDataset(
            dataset_root, cache_dir=cache_dir, split="all", context=1, horizon=1, progress=False
        )
    np.testing.assert_array_equal(rebuilt.frames_array(), reference)
    with open(frames_file, "r+b") as f:  # truncated
        f.truncate(100)
    rebuilt = WindowDataset(
        dataset_root, cache_dir=cache_dir, split="all", context=1, horizon=1, progress=False
    )
    np.testing.assert_array_equal(rebuilt.frames_array(), reference)

    other = WindowDataset(
        dataset_root, cache_dir=cache_dir, split="all", context=1, horizon=1, resolution=16, progress=False
    )
    assert other.fingerprint != first.fingerprint and len(list(cache_dir.glob("frames-*"))) == 2
    # the default cache lives inside the dataset
    default = WindowDataset(dataset_root, split="all", context=1, horizon=1, progress=False)
    assert (dataset_root / ".ghvae-cache" / f"frames-{default.fingerprint}" / "manifest.json").is_file()


def test_fingerprint_follows_content_not_location(dataset_root: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataset_root, copy, ignore=shutil.ignore_patterns(".ghvae-cache"))
    a = WindowDataset(dataset_root, split="all", context=1, horizon=1, progress=False)
    b = WindowDataset(copy, split="all", context=1, horizon=1, progress=False)
    assert a.fingerprint == b.fingerprint
    c = WindowDataset(copy, image_key=STILL, split="all", context=1, horizon=1, progress=False)
    assert c.fingerprint != a.fingerprint


def test_reads_the_local_hub_cache_offline(
    dataset_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "lerobot-home"
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    ignore = shutil.ignore_patterns(".ghvae-cache")
    shutil.copytree(dataset_root, home / "someone" / "toy", ignore=ignore)
    local = WindowDataset("someone/toy", split="all", context=1, horizon=1, progress=False)
    assert local.root == home / "someone" / "toy"
    # a revision snapshot in lerobot's Hub cache, as snapshot_download leaves it
    commit = hashlib.sha1(b"toy").hexdigest()
    repo = home / "hub" / "datasets--someone--snap"
    shutil.copytree(dataset_root, repo / "snapshots" / commit, ignore=ignore)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    snap = WindowDataset("someone/snap", split="all", context=1, horizon=1, progress=False)
    assert snap.root == repo / "snapshots" / commit and len(snap) == len(local)
    assert not (snap.root / ".ghvae-cache").exists()  # caches of Hub snapshots live outside them
    with pytest.raises(DataError, match="not on this machine"):
        WindowDataset("someone/absent", split="all", progress=False)


def test_nan_or_infinite_actions_are_refused_when_the_dataset_opens(
    dataset_root: Path, tmp_path: Path
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    for bad in (np.nan, np.inf):
        copy = tmp_path / f"bad-{bad}"
        shutil.copytree(dataset_root, copy)
        [data] = sorted((copy / "data").glob("chunk-*/file-*.parquet"))
        table = pq.read_table(data)
        actions = np.array(table.column("action").to_pylist(), np.float32)
        actions[11, 1] = bad  # episode 1, frame 4
        column = pa.array(list(actions), type=table.schema.field("action").type)
        pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", column), data)
        with pytest.raises(
            DataError, match=r"1 frames of 'action' hold NaN or infinite actions .* frame index 11"
        ):
            WindowDataset(copy, split="all", progress=False, context=2, horizon=3)
        WindowDataset(
            copy, split="all", progress=False, context=2, horizon=3, action_key=None
        )  # the frames themselves are fine
