"""Step time and peak memory of one greedy stage of the `demo` preset, K = 1..3, and the feature cache's gain.

    uv run python bench/bench_stage.py [--steps 10] [--batch 8]

For each K: seconds per training step of greedy stage K (frames in, frozen encoders recomputed), the
same with the frozen encoders' features read from a cache (K >= 2), their ratio, and the process's peak
resident memory. Synthetic 64x64 data (context 2, horizon 10): the numbers are the model's, not the
data loader's.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import torch

from ghvae.config import load_model_config
from ghvae.features import build_feature_cache
from ghvae.synthetic import SyntheticShapes
from ghvae.train import StageConfig, collate, prepare_stage_model, stage_step, train_stage


def time_steps(config: StageConfig, dataset: SyntheticShapes, steps: int, cache=None) -> float:
    model, params, _, _ = prepare_stage_model(config)
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    batches = [
        collate(dataset, list(range(i * config.batch_size, (i + 1) * config.batch_size)), cache)
        for i in range(steps + 1)
    ]
    stage_step(model, optimizer, params, batches[0], context=2)  # warm-up: allocator, oneDNN primitives
    start = time.perf_counter()
    for batch in batches[1:]:
        stage_step(model, optimizer, params, batch, context=2)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args()
    data = {
        "kind": "synthetic",
        "episodes": 16,
        "episode_length": 16,
        "resolution": 64,
        "context": 2,
        "horizon": 10,
    }
    dataset = SyntheticShapes(**{k: v for k, v in data.items() if k != "kind"}, split="all")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, horizon 10, context 2, 64x64"
    )
    print(f"{'K':>2} {'s/step (recompute)':>19} {'s/step (cache)':>15} {'ratio':>6} {'peak RSS GiB':>13}")
    with tempfile.TemporaryDirectory() as tmp:
        init = None
        for k in (1, 2, 3):
            model = load_model_config("demo", num_modules=k).to_dict()
            config = StageConfig(
                output=f"{tmp}/s{k}", model=model, data=data, init=init, steps=2, batch_size=args.batch
            )
            recompute = time_steps(config, dataset, args.steps)
            cached = ratio = float("nan")
            if k > 1:
                cache = build_feature_cache(
                    Path(init),
                    dataset.frames_array(),
                    k - 1,
                    Path(f"{tmp}/c{k}"),
                    dataset_fingerprint=dataset.fingerprint,
                    dtype="float16",
                )
                cached_config = StageConfig(**{**config.__dict__, "feature_cache": f"{tmp}/c{k}"})
                cached = time_steps(cached_config, dataset, args.steps, cache)
                ratio = recompute / cached
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
            print(f"{k:>2} {recompute:>19.3f} {cached:>15.3f} {ratio:>6.2f} {peak:>13.2f}", flush=True)
            init = train_stage(config)["model"]


if __name__ == "__main__":
    main()
