"""A job process: read the job file, call one library function, write the result and exit with a status.

Exit codes the scheduler reads: 0 done, 3 cancelled (resume continues), 4 an input it depends on is
invalid (the scheduler rebuilds it), 2 a user-facing error, anything else a crash.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from ghvae.fileio import atomic_write_json

EXIT_CANCELLED = 3
EXIT_INVALID_INPUT = 4


def run_job(job_file: Path) -> int:
    job = json.loads(Path(job_file).read_text())
    work = Path(job["work_dir"])
    kind, spec = job["kind"], job["spec"]
    if kind in ("train", "finetune"):
        from ghvae.features import FeatureCacheError
        from ghvae.train import StageCancelled, StageConfig, train_stage

        try:
            train_stage(StageConfig.from_dict({**spec, "output": str(work)}))
        except StageCancelled as error:
            print(f"cancelled: {error}", file=sys.stderr)
            return EXIT_CANCELLED
        except FeatureCacheError as error:
            print(f"feature cache invalid: {error}", file=sys.stderr)
            return EXIT_INVALID_INPUT
        return 0
    result = {"prepare": prepare, "cache": cache, "collect": collect}[kind](spec, work)
    atomic_write_json(work / "result.json", result)
    return 0


def prepare(spec: dict[str, Any], work: Path) -> dict[str, Any]:
    """Open the dataset once: decodes its frames into the memory-mapped frame cache."""
    from ghvae.sources import open_dataset

    dataset = open_dataset(spec["data"], "all")
    return {"fingerprint": dataset.fingerprint, "frames": int(dataset.num_frames), "windows": len(dataset)}


def cache(spec: dict[str, Any], work: Path) -> dict[str, Any]:
    """Features of encoders 1..levels for every frame; an existing cache is reused only if exactly valid."""
    from ghvae.features import FeatureCache, FeatureCacheError, build_feature_cache, cache_key
    from ghvae.sources import open_dataset

    dataset = open_dataset(spec["data"], "all")
    checkpoint, levels, dtype = Path(spec["checkpoint"]), spec["levels"], spec["dtype"]
    key = cache_key(checkpoint, levels, dataset.fingerprint, dtype)
    out = work / "features"
    if out.exists():
        try:
            existing = FeatureCache.open(out, levels)
            if existing.manifest["key"] == key:
                return {"path": str(out), "key": key, "reused": True}
            print(f"feature cache {out} is for other weights or data; rebuilding", file=sys.stderr)
        except (FeatureCacheError, json.JSONDecodeError, ValueError) as error:
            print(f"feature cache {out} is unusable ({error}); rebuilding", file=sys.stderr)
        import shutil

        shutil.rmtree(out)
    build_feature_cache(
        checkpoint, dataset.frames_array(), levels, out, dataset_fingerprint=dataset.fingerprint, dtype=dtype
    )
    return {"path": str(out), "key": key, "reused": False}


def collect(spec: dict[str, Any], work: Path) -> dict[str, Any]:
    from ghvae.data.collect import collect_dataset, report_dict

    out = Path(spec["out"])
    info = out / "meta" / "info.json"
    if info.is_file() and json.loads(info.read_text()).get("total_episodes", 0) >= spec["episodes"]:
        print(f"{out} already holds the episodes asked for; not collecting again", file=sys.stderr)
        return {"out": str(out), "reused": True}
    report = collect_dataset(
        env=spec["env"],
        out=out,
        episodes=spec["episodes"],
        steps=spec["steps"],
        workers=spec["workers"],
        seed=spec["seed"],
        policy=spec["policy"],
        env_kwargs=spec.get("env_kwargs") or None,
    )
    return {
        "out": str(out),
        **{k: v for k, v in report_dict(report).items() if isinstance(v, int | float | str)},
    }


def main(job_file: Path) -> int:
    try:
        return run_job(job_file)
    except GhvaeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
