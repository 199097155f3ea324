"""The orchestrator: plans, one process per job, the feature cache, resume, cancel, Ray, torchrun."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from safetensors.torch import load_file

from ghvae.errors import GhvaeError
from ghvae.features import FeatureCache, FeatureCacheError, build_feature_cache
from ghvae.synthetic import SyntheticShapes
from orchestrator.plan import PlanError, load_plan
from orchestrator.store import Store, job_process_alive

REPO = Path(__file__).resolve().parents[1]

TINY_PLAN = {
    "name": "tiny",
    "seed": 0,
    "dataset": {
        "synthetic": {"episodes": 24, "episode_length": 10},
        "resolution": 32,
        "context": 2,
        "horizon": 4,
    },
    "model": {"preset": "tiny", "modules": 2},
    "stages": {
        "steps": 12,
        "batch_size": 4,
        "lr": 0.003,
        "checkpoint_every": 4,
        "log_every": 2,
        "cache_dtype": "float32",
    },
    "resources": {"retries": 0, "max_parallel": 2},
    "report": False,
}


def write_plan(tmp: Path, name: str, /, **changes) -> Path:
    plan = json.loads(json.dumps(TINY_PLAN))
    for dotted, value in changes.items():
        node = plan
        *head, last = dotted.split("__")
        for key in head:
            node = node.setdefault(key, {})
        node[last] = value
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def ghvae(
    *args: str, check: bool = True, timeout: float = 300, env: dict | None = None
) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [sys.executable, "-m", "ghvae_cli.main", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    if check:
        assert done.returncode == 0, done.stderr[-4000:]
    return done


def jobs_of(runs: Path, run_id: str) -> dict[str, dict]:
    return {j["id"]: j for j in Store(runs).jobs(run_id)}


def final_weights(runs: Path, run_id: str) -> dict[str, torch.Tensor]:
    final = Path(json.loads((runs / run_id / "run.json").read_text())["final_model"])
    return load_file(final / "module_2.safetensors")


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    tmp = tmp_path_factory.mktemp("local")
    runs = tmp / "runs"
    run_id = ghvae(
        "submit", str(write_plan(tmp, "tiny", report=True)), "--runs-dir", str(runs)
    ).stdout.split()[0]
    return runs, run_id


@pytest.mark.xdist_group("local_run")  # one worker builds the module fixture once
def test_a_tiny_plan_runs_every_job_in_its_own_process_and_stage_two_reads_the_cache(
    local_run, tmp_path: Path
) -> None:
    runs, run_id = local_run
    jobs = jobs_of(runs, run_id)
    assert list(jobs) == ["prepare", "train-1", "cache-1", "train-2", "report"]
    assert all(j["state"] == "done" and j["attempts"] == 1 for j in jobs.values())
    assert len({j["pid"] for j in jobs.values()}) == 5
    report = (runs / run_id / "report.md").read_text()
    assert "## Stages" in report and "train-2" in report and "## Memory" in report
    stage2 = json.loads((Path(jobs["train-2"]["work_dir"]) / "result.json").read_text())
    assert stage2["feature_cache"] and stage2["encoders_loaded"] == []
    assert jobs["train-2"]["peak_memory"] > 0
    status = json.loads(ghvae("status", run_id, "--runs-dir", str(runs), "--json").stdout)
    assert [j["state"] for j in status["jobs"]] == ["done"] * 5 and status["jobs"][1]["last_loss"] > 0

    # The same plan without the cache, in the same runs directory: shared jobs are reused, not redone,
    # and the final model equals the cached one to float tolerance.
    plain = ghvae(
        "submit", str(write_plan(tmp_path, "plain", stages__feature_cache=False)), "--runs-dir", str(runs)
    ).stdout.split()[0]
    again = jobs_of(runs, plain)
    assert again["prepare"]["reused"] and again["train-1"]["reused"] and not again["train-2"]["reused"]
    cached, uncached = final_weights(runs, run_id), final_weights(runs, plain)
    for key in cached:
        torch.testing.assert_close(cached[key], uncached[key], rtol=1e-4, atol=1e-5)


def wait(predicate, timeout: float = 600, what: str = "condition") -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def start_submit(plan: Path, runs: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ghvae_cli.main", "submit", str(plan), "--runs-dir", str(runs)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def running_run(runs: Path) -> str:
    wait(lambda: (runs / "state.sqlite").exists() and Store(runs).runs(), what="the run to be recorded")
    return Store(runs).runs()[-1]["id"]


def test_sigkill_of_a_stage_then_resume_keeps_finished_jobs_and_steps(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(tmp_path, "kill", model__modules=1, stages__steps=40, stages__checkpoint_every=5)
    submit = start_submit(plan, runs)
    run_id = running_run(runs)
    wait(lambda: jobs_of(runs, run_id)["train-1"]["state"] == "running", what="train-1 to start")
    work = Path(jobs_of(runs, run_id)["train-1"]["work_dir"])
    wait(lambda: list((work / "checkpoints").glob("step-*/manifest.json")), what="a checkpoint")
    os.kill(jobs_of(runs, run_id)["train-1"]["pid"], signal.SIGKILL)
    submit.communicate(timeout=120)
    assert submit.returncode != 0 and Store(runs).run(run_id)["state"] == "failed"
    prepare_before = jobs_of(runs, run_id)["prepare"]
    ghvae("resume", run_id, "--runs-dir", str(runs))
    jobs = jobs_of(runs, run_id)
    assert jobs["prepare"]["started"] == prepare_before["started"], "a finished job was re-run"
    result = json.loads((work / "result.json").read_text())
    assert result["resumed_from_step"] >= 5 and Store(runs).run(run_id)["state"] == "done"
    assert jobs["train-1"]["attempts"] == 2, "resume forgot the attempt that was killed"


def test_cancel_stops_at_a_checkpoint_and_resume_finishes(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(
        tmp_path, "cancel", model__modules=1, stages__steps=300, stages__checkpoint_every=100000
    )
    submit = start_submit(plan, runs)
    run_id = running_run(runs)
    wait(
        lambda: (Path(jobs_of(runs, run_id)["train-1"]["work_dir"]) / "metrics.jsonl").exists(),
        what="training",
    )
    from ghvae_cli.main import main

    # in this process: a fresh interpreter's start-up (seconds on a loaded machine) can outlast the stage
    assert main(["cancel", run_id, "--runs-dir", str(runs)]) == 0
    submit.communicate(timeout=120)
    jobs = jobs_of(runs, run_id)
    assert Store(runs).run(run_id)["state"] == "cancelled" and jobs["train-1"]["state"] == "cancelled"
    work = Path(jobs["train-1"]["work_dir"])
    step = int(next((work / "checkpoints").iterdir()).name.removeprefix("step-"))
    assert 0 < step < 300
    ghvae("resume", run_id, "--runs-dir", str(runs))
    result = json.loads((work / "result.json").read_text())
    assert result["resumed_from_step"] == step and Store(runs).run(run_id)["state"] == "done"
    assert jobs_of(runs, run_id)["prepare"]["started"] == jobs["prepare"]["started"]


def first_stage(tmp_path: Path, **data: int) -> tuple[dict[str, Any], dict[str, Any], SyntheticShapes]:
    """Stage 1 of the tiny model, two steps on synthetic data: (data spec, its result, the dataset)."""
    from ghvae.config import load_model_config
    from ghvae.train import StageConfig, train_stage

    data = {"kind": "synthetic", "resolution": 32, "context": 2, **data}
    model = load_model_config("tiny", num_modules=1).to_dict()
    first = train_stage(StageConfig(output=str(tmp_path / "s1"), model=model, data=data, steps=2))
    return data, first, SyntheticShapes(**{k: v for k, v in data.items() if k != "kind"}, split="all")


def test_feature_cache_is_invalidated_by_other_weights_or_data_and_a_truncated_file_is_rebuilt(
    tmp_path: Path,
) -> None:
    from ghvae.config import load_model_config
    from ghvae.specs import CacheJob
    from ghvae.train import StageConfig, train_stage
    from ghvae_cli.jobs import cache

    data, first, dataset = first_stage(tmp_path, episodes=8, episode_length=8, horizon=4)
    model = load_model_config("tiny", num_modules=1).to_dict()
    spec = CacheJob(checkpoint=first["model"], levels=1, data=data, dtype="float16")
    made = cache(spec, tmp_path / "job")
    assert made["reused"] is False and cache(spec, tmp_path / "job")["reused"] is True
    features = FeatureCache.open(Path(made["path"]), 1)
    features.check_valid_for(Path(first["model"]), dataset)
    other_data = SyntheticShapes(**{k: v for k, v in data.items() if k != "kind"} | {"seed": 1}, split="all")
    with pytest.raises(FeatureCacheError, match="computed for dataset"):
        features.check_valid_for(Path(first["model"]), other_data)
    retrained = train_stage(StageConfig(output=str(tmp_path / "s1b"), model=model, data=data, steps=3))
    with pytest.raises(FeatureCacheError, match="other weights of encoders"):
        features.check_valid_for(Path(retrained["model"]), dataset)
    level = Path(made["path"]) / "level_1.npy"
    level.write_bytes(level.read_bytes()[:-100])
    with pytest.raises(FeatureCacheError, match="truncated"):
        FeatureCache.open(Path(made["path"]), 1)
    rebuilt = cache(spec, tmp_path / "job")
    assert rebuilt["reused"] is False
    FeatureCache.open(Path(rebuilt["path"]), 1)
    fresh = build_feature_cache(
        Path(first["model"]),
        dataset.frames_array(),
        1,
        tmp_path / "fresh",
        dataset_fingerprint=dataset.fingerprint,
    )
    assert torch.equal(
        fresh.gather(torch.arange(4)[None])[0],
        FeatureCache.open(Path(rebuilt["path"])).gather(torch.arange(4)[None])[0],
    )


def test_feature_cache_holds_what_the_encoders_compute_in_the_hosts_precision(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stage on the cache must see the features an uncached stage and prediction compute: under bf16
    autocast where the host has it (forced here, so the check runs on any CPU)."""
    from ghvae import precision
    from ghvae.checkpoint import load_model
    from ghvae.features import cache_key

    _, first, dataset = first_stage(tmp_path, episodes=4, episode_length=6, horizon=3)
    checkpoint = Path(first["model"])
    frames = dataset.frames_array()[:8]
    monkeypatch.setattr(precision, "_cpu_has_bf16", lambda: True)
    monkeypatch.delenv(precision.ENV, raising=False)
    bf16 = build_feature_cache(
        checkpoint, frames, 1, tmp_path / "bf16", dataset_fingerprint="d", dtype="float32"
    )
    model, _ = load_model(checkpoint)
    with torch.no_grad(), precision.autocast("cpu"):
        expected = model.encode(torch.from_numpy(frames).float() / 255.0, 1)[0].float()
    assert bf16.manifest["precision"] == "bfloat16"
    assert torch.equal(bf16.gather(torch.arange(8)[None])[0][0], expected)
    monkeypatch.setenv(precision.ENV, "fp32")
    fp32 = build_feature_cache(
        checkpoint, frames, 1, tmp_path / "fp32", dataset_fingerprint="d", dtype="float32"
    )
    assert fp32.manifest["precision"] == "fp32" and fp32.manifest["key"] == cache_key(
        checkpoint, 1, "d", "float32"
    )
    assert fp32.manifest["key"] != bf16.manifest["key"]
    assert not torch.equal(fp32.gather(torch.arange(8)[None])[0][0], expected)


def test_two_plans_submitted_at_once_both_finish_sharing_their_common_job(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    a = start_submit(write_plan(tmp_path, "a", model__modules=1, stages__steps=4), runs)
    b = start_submit(write_plan(tmp_path, "b", model__modules=1, stages__steps=6), runs)
    for process in (a, b):
        _, err = process.communicate(timeout=300)
        assert process.returncode == 0, err[-3000:]
    store = Store(runs)
    assert [r["state"] for r in store.runs()] == ["done", "done"]
    prepares = [jobs_of(runs, r["id"])["prepare"] for r in store.runs()]
    assert prepares[0]["work_dir"] == prepares[1]["work_dir"]
    log = Path(prepares[0]["log_path"]).read_text()
    assert log.count("=== ") == 1, "the shared prepare job ran twice"


def test_a_stage_with_two_processes_runs_under_torchrun(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(
        tmp_path,
        "ddp",
        model__modules=1,
        stages__steps=4,
        stages__batch_size=2,
        resources__processes_per_stage=2,
        resources__device="cpu",
    )
    run_id = ghvae("submit", str(plan), "--runs-dir", str(runs)).stdout.split()[0]
    result = json.loads((Path(jobs_of(runs, run_id)["train-1"]["work_dir"]) / "result.json").read_text())
    assert result["world_size"] == 2 and result["replicas_identical"]


@pytest.mark.xdist_group("local_run")  # one worker builds the module fixture once
def test_the_ray_backend_runs_the_same_plan_with_the_same_result(local_run, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).parent / "ray"
    port = 6390
    # Ray 2.61 authenticates every cluster with a token: the head and our driver share a fresh one.
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_TOKEN": secrets.token_hex(16),
    }
    start = [
        str(ray_bin),
        "start",
        "--head",
        "--node-ip-address",
        "127.0.0.1",
        "--port",
        str(port),
        "--num-cpus",
        "2",
        "--include-dashboard",
        "false",
        "--disable-usage-stats",
    ]
    try:
        subprocess.run(start, check=True, capture_output=True, env=env, timeout=120)
        runs = tmp_path / "runs"
        out = ghvae(
            "submit",
            str(write_plan(tmp_path, "tiny")),
            "--backend",
            "ray",
            "--address",
            f"127.0.0.1:{port}",
            "--runs-dir",
            str(runs),
            timeout=400,
            env=env,
        )
        run_id = out.stdout.split()[0]
        assert Store(runs).run(run_id)["backend"] == "ray"
        assert all(j["state"] == "done" for j in jobs_of(runs, run_id).values())
        local_runs, local_id = local_run
        ray_weights, local_weights = final_weights(runs, run_id), final_weights(local_runs, local_id)
        for key in local_weights:
            torch.testing.assert_close(ray_weights[key], local_weights[key], rtol=0, atol=0)
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, env=env, timeout=120)


def test_end_to_end_mode_trains_every_module_from_scratch_in_one_job(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(tmp_path, "e2e", stages__mode="end-to-end", stages__steps=6)
    run_id = ghvae("submit", str(plan), "--runs-dir", str(runs)).stdout.split()[0]
    jobs = jobs_of(runs, run_id)
    assert list(jobs) == ["prepare", "train-e2e"] and jobs["train-e2e"]["state"] == "done"
    result = json.loads((Path(jobs["train-e2e"]["work_dir"]) / "result.json").read_text())
    assert result["mode"] == "e2e" and result["encoders_loaded"] == [] and result["steps"] == 6
    weights = final_weights(runs, run_id)  # module 2 exists and was trained with module 1, from scratch
    assert weights and all(torch.isfinite(w).all() for w in weights.values())


def fake_lerobot(root: Path, features: dict, lengths: tuple[int, ...] = (12, 12)) -> Path:
    """The metadata of a LeRobot v3 dataset (what a plan is checked against), without its frames."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": 10, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    starts = [sum(lengths[:i]) for i in range(len(lengths))]
    table = pa.table(
        {"episode_index": list(range(len(lengths))), "length": list(lengths), "dataset_from_index": starts}
    )
    pq.write_table(table, root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


SYNTHETIC_OFF = {"dataset__synthetic": None}
GOALS = {"env": "tabletop-push", "episodes": 2, "steps": 12, "policy": "goal"}
BAD_PLANS = [
    ({"stages__lr": "fast"}, "stages.lr"),
    ({"stages__stepz": 3}, "stages.stepz: unknown key"),
    ({"model__modules": 0}, "model.modules"),
    ({"model__modules": 9}, "defines 4 modules"),
    ({"dataset__horizon": 20}, "exceeds synthetic episode_length"),
    ({"resources__backend": "slurm"}, "resources.backend"),
    ({"model__preset": "huge"}, "unknown preset"),
    ({"evaluations": [{"kind": "plan"}]}, "evaluations.0: a plan evaluation needs env and tasks"),
    ({"sweep": {"grid": {"model.modules": [1, 7]}}}, "sweep member {'model.modules': 7}"),
    ({"model__preset": "svg-demo", "model__modules": 1}, "set stages.mode: end-to-end"),
    ({"model__preset": "svg-demo", "stages__mode": "end-to-end"}, "set modules: 1"),
    ({"model__modules": 2, "stages__rollout": True}, "cannot read the feature cache of true frames"),
    # a sweep with an empty axis has no member at all
    (
        {"sweep": {"grid": {"model.modules": []}}},
        "sweep.grid: ['model.modules'] has no values",
    ),
    ({"sweep": {"members": [{"seed.x": 1}]}}, "sweep: seed.x does not name a mapping field"),
    # nested maps are validated when the plan is loaded, not when their stage starts
    ({"stages__per_module": {2: {"stepz": 3}}}, "stages.per_module.2.stepz: unknown key"),
    ({"stages__per_module": {2: {"lr": -1}}}, "stages.per_module.2.lr: Input should be greater than 0"),
    ({"stages__per_module": {5: {"steps": 3}}}, "stages.per_module.5: no module 5"),
    ({"stages__options": {"checkpoint_frozen": True}}, "stages.options.checkpoint_frozen: unknown option"),
    ({"model__overrides": {"betta": 1e-4}}, "unknown field(s) ['betta']"),
    ({"model__overrides": {"beta": "high"}}, "model.beta must be float, got 'high'"),
    ({"model__overrides": {"beta": "1e-5"}}, "YAML reads 1e-5 as text: write it with a dot"),
    ({"model__overrides": {"modules": {7: {"channels": 8}}}}, "7 must be a module k = 1..4"),
    ({"model__overrides": {"modules": {1: {"channels": "wide"}}}}, "model.modules[0].channels must be int"),
    ({"model__overrides": {"modules": {0: {"channels": 8}}}}, "0 must be a module k = 1..4"),
    # what the plan names on disk must exist (or be collected by the plan)
    ({**SYNTHETIC_OFF, "dataset__root": "/no/such/data"}, "dataset.root: /no/such/data holds no LeRobot"),
    (
        {"evaluations": [{"kind": "plan", "env": "no-such-env-v9", "tasks": "t", "collect_tasks": GOALS}]},
        "evaluations.0.env: unknown environment 'no-such-env-v9'",
    ),
    (
        {"evaluations": [{"kind": "plan", "env": "metaworld/nope-v3", "tasks": "t", "collect_tasks": GOALS}]},
        "evaluations.0.env: unknown Meta-World task 'nope-v3'",
    ),
    (
        {"evaluations": [{"kind": "plan", "env": "tabletop-push", "tasks": "/no/such/goals"}]},
        "evaluations.0.tasks: /no/such/goals holds no LeRobot dataset of goal episodes",
    ),
    # a run name is a directory under the runs directory
    ({"name": "../../../x"}, "name: '../../../x' cannot name a run directory"),
    ({"name": "a/b"}, "cannot name a run directory"),
    ({"name": ".hidden"}, "cannot name a run directory"),
]


@pytest.mark.parametrize(("changes", "message"), BAD_PLANS)
def test_a_malformed_plan_is_refused_with_its_field_path(tmp_path: Path, changes: dict, message: str) -> None:
    path = write_plan(tmp_path, "bad", **changes)
    with pytest.raises(PlanError) as error:
        load_plan(path)
    assert message in str(error.value) and str(path) in str(error.value)
    assert "\n" not in str(error.value)


def refused(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    """Run the CLI in this process; it must exit 2 with a single line on stderr, which is returned."""
    from ghvae_cli.main import main

    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_every_refused_plan_is_one_line_exit_2_and_writes_no_state(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    runs = tmp_path / "runs"
    plans = [write_plan(tmp_path, f"bad{i}", **changes) for i, (changes, _) in enumerate(BAD_PLANS)]
    plans.append(write_plan(tmp_path, "ray", resources__backend="ray"))
    for path, (_, message) in zip(plans, [*BAD_PLANS, (None, "needs --address")], strict=True):
        err = refused(["submit", str(path), "--runs-dir", str(runs)], capsys)
        assert message in err and str(path) in err
    assert not runs.exists(), "a refused plan wrote state"
    # --backend ray on the command line: refused before any run is recorded, also where nothing listens
    tiny = write_plan(tmp_path, "tiny")
    assert "needs --address" in refused(
        ["submit", str(tiny), "--backend", "ray", "--runs-dir", str(runs)], capsys
    )
    err = refused(
        ["submit", str(tiny), "--backend", "ray", "--address", "127.0.0.1:9", "--runs-dir", str(runs)], capsys
    )
    assert "nothing answers at Ray address 127.0.0.1:9" in err
    assert not runs.exists()


def test_a_plan_file_that_is_not_utf8_or_repeats_a_key_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    runs = tmp_path / "runs"
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"name: x\n\xff\xfe\x00\x01 junk")
    assert "not a text file (byte 8 is not UTF-8)" in refused(
        ["submit", str(binary), "--runs-dir", str(runs)], capsys
    )
    twice = tmp_path / "twice.yaml"
    text = yaml.safe_dump(TINY_PLAN).replace("  steps: 12\n", "  steps: 2\n  steps: 1000000\n")
    twice.write_text(text)
    err = refused(["submit", str(twice), "--runs-dir", str(runs)], capsys)
    assert "key 'steps' is given twice" in err and str(twice) in err
    assert not runs.exists()


def test_a_dataset_on_disk_is_checked_for_its_image_and_action_keys(tmp_path: Path) -> None:
    image = {"dtype": "image", "shape": [32, 32, 3]}
    root = fake_lerobot(
        tmp_path / "data", {"observation.image": image, "action": {"dtype": "float32", "shape": [4]}}
    )
    common = {**SYNTHETIC_OFF, "dataset__root": str(root)}
    with pytest.raises(
        PlanError, match="dataset.image_key: 'observation.images.top' is not an image or video feature"
    ):
        load_plan(write_plan(tmp_path, "img", **common, dataset__image_key="observation.images.top"))
    with pytest.raises(PlanError, match="dataset.action_key: 'act' is not a feature"):
        load_plan(write_plan(tmp_path, "act", **common, dataset__action_key="act"))
    _, [(_, plan)] = load_plan(write_plan(tmp_path, "ok", **common, dataset__image_key="observation.image"))
    assert plan.dataset.image_key == "observation.image"


def test_a_sweep_expands_into_one_run_per_member() -> None:
    from orchestrator.jobs import expand
    from orchestrator.plan import sweep_members, validate_plan_mapping

    raw = json.loads(json.dumps(TINY_PLAN)) | {
        "sweep": {"grid": {"model.modules": [1, 2], "model.prior": ["learned", "uniform"]}}
    }
    members = sweep_members(raw)
    assert [o for o, _ in members] == [
        {"model.modules": 1, "model.prior": "learned"},
        {"model.modules": 1, "model.prior": "uniform"},
        {"model.modules": 2, "model.prior": "learned"},
        {"model.modules": 2, "model.prior": "uniform"},
    ]
    plans = [expand(validate_plan_mapping(data, "sweep")) for _, data in members]
    # K = 1 and K = 2 with the same prior share their first stage.
    assert plans[0][1].key == plans[2][1].key and plans[0][1].key != plans[1][1].key


def test_a_collection_with_more_workers_is_the_same_job(tmp_path: Path) -> None:
    """Episode i depends on (seed, i) only, so the worker count stays out of every key: a plan that only
    collects with more workers reuses another's data and stages; a different seed does not."""
    from orchestrator.jobs import expand

    def keys(**collect) -> dict[str, str]:
        raw = json.loads(json.dumps(TINY_PLAN))
        raw["dataset"].pop("synthetic")
        raw["dataset"]["root"] = str(tmp_path / "data")
        raw["dataset"]["collect"] = {"env": "tabletop-push", "episodes": 4, "steps": 6, "policy": "explore"}
        raw["dataset"]["collect"].update(collect)
        (tmp_path / "p.yaml").write_text(yaml.safe_dump(raw))
        return {j.id: j.key for j in expand(load_plan(tmp_path / "p.yaml")[1][0][1])}

    one, two, seeded = keys(workers=1), keys(workers=2), keys(workers=1, seed=1)
    assert one == two
    assert all(seeded[i] != one[i] for i in one)


def test_every_run_of_a_sweep_reads_back_its_own_member_plan(tmp_path: Path) -> None:
    """A member's overrides go through the store as JSON; per-module keys (ints in YAML) come back as text,
    and the scheduler must still find the member (it once raised StopIteration launching such a run)."""
    from orchestrator.scheduler import create_runs, run_plan

    members = [{}, {"stages.per_module": {2: {"steps": 5}}}, {"model.modules": 1}]
    plan = write_plan(tmp_path, "swept", sweep={"members": members})
    runs = tmp_path / "runs"
    run_ids = create_runs(plan, runs)
    plans = [run_plan(Store(runs), run_id) for run_id in run_ids]
    assert [p.stages.for_module(2).steps for p in plans[:2]] == [12, 5]
    assert [p.model.modules for p in plans] == [2, 2, 1]


@pytest.mark.parametrize("plan", sorted((REPO / "jobs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_plan_validates_and_expands(plan: Path) -> None:
    """Every field is checked here; what a plan names on disk (the RoboNet export) may be elsewhere."""
    from orchestrator.jobs import expand
    from orchestrator.plan import load_yaml_unique, sweep_members, validate_plan_mapping

    raw = load_yaml_unique(plan.read_text())
    for _, data in sweep_members(raw, str(plan)):
        member = validate_plan_mapping(data, str(plan))
        jobs = expand(member)
        greedy = [f"train-{k}" for k in range(1, member.model.modules + 1)]
        expected = greedy if member.stages.mode == "greedy" else ["train-e2e"]
        assert [j.id for j in jobs if j.kind == "train"] == expected


@pytest.mark.parametrize(("field", "value"), [("hold", True), ("min_prefix", 3)])
def test_a_plan_evaluation_passes_its_planner_setting_to_the_planner_and_keys_apart(
    tmp_path: Path, field: str, value: Any
) -> None:
    from ghvae.planning.planners import PlannerConfig
    from ghvae.specs import PlanEvalJob
    from ghvae_cli.jobs import plan_evaluation
    from orchestrator.jobs import expand

    evaluation = {
        "kind": "plan",
        "env": "tabletop-push",
        "tasks": str(tmp_path / "goals"),
        "collect_tasks": GOALS,
        "references": ["oracle"],
    }
    default = getattr(PlannerConfig(), field)
    keys, requests = {}, {}
    for chosen in (default, value):
        _, [(_, plan)] = load_plan(
            write_plan(tmp_path, f"{field}{chosen}", evaluations=[{**evaluation, field: chosen}])
        )
        job = next(j for j in expand(plan) if j.id == "eval-plan-1-oracle")
        if chosen == default:
            assert field not in job.spec  # absent at its default: the keys of earlier runs still hold
        keys[chosen], requests[chosen] = job.key, plan_evaluation(PlanEvalJob(**job.spec), tmp_path)
    assert getattr(requests[value].planner, field) == value
    assert getattr(requests[default].planner, field) == default and keys[value] != keys[default]


def test_a_plan_evaluation_without_max_steps_leaves_the_trial_length_to_the_task_set(tmp_path: Path) -> None:
    from ghvae.specs import PlanEvalJob
    from ghvae_cli.jobs import plan_evaluation
    from orchestrator.jobs import expand

    goals = {k: v for k, v in GOALS.items() if k != "steps"}
    evaluation = {"kind": "plan", "env": "tabletop-push", "tasks": str(tmp_path / "goals")}
    requests = {}
    for max_steps in (None, 50):
        chosen = {"max_steps": max_steps} if max_steps else {}
        path = write_plan(
            tmp_path, f"steps{max_steps}", evaluations=[{**evaluation, **chosen, "collect_tasks": goals}]
        )
        _, [(_, plan)] = load_plan(path)
        jobs = {j.id: j for j in expand(plan)}
        assert jobs["tasks-1"].spec["steps"] == 12  # goal episodes default to the calibrated length
        spec = {**jobs["eval-plan-1-checkpoint"].spec, "model": str(tmp_path / "model")}  # as resolved
        requests[max_steps] = plan_evaluation(PlanEvalJob(**spec), tmp_path)
    assert requests[None].max_steps is None  # `eval plan` takes the task set's calibration (20)
    assert requests[50].max_steps == 50


def test_read_commands_never_create_a_runs_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    typo = tmp_path / "TYPO"
    for argv in (["status"], ["status", "r"], ["logs", "r"], ["cancel", "r"], ["resume", "r"]):
        err = refused([*argv, "--runs-dir", str(typo)], capsys)
        assert f"no runs in {typo}: it has no state.sqlite" in err
    assert not typo.exists()


def test_a_damaged_or_emptied_state_database_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    for name, damage in (("garbage", b"this is not a database" * 100), ("emptied", b"")):
        runs = tmp_path / name
        Store(runs, create=True)
        (runs / "tiny-1").mkdir()
        (runs / "tiny-1" / "run.json").write_text("{}")
        (runs / "state.sqlite").write_bytes(damage)
        err = refused(["status", "--runs-dir", str(runs)], capsys)
        assert f"{runs / 'state.sqlite'} is not a usable state database" in err
        assert "1 run directories remain beside it" in err
        assert (runs / "state.sqlite").read_bytes() == damage, "the damaged database was re-initialised"


def test_an_internal_error_is_one_line_with_its_log_and_debug_prints_the_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ghvae_cli import cmd_orchestrator
    from ghvae_cli.main import main

    def broken(args: object) -> int:
        raise ZeroDivisionError("a bug")

    def interrupted(args: object) -> int:
        raise KeyboardInterrupt

    monkeypatch.setenv("GHVAE_LOG_DIR", str(tmp_path / "logs"))
    monkeypatch.delenv("GHVAE_DEBUG", raising=False)
    monkeypatch.setattr(cmd_orchestrator, "status_command", broken)
    assert main(["status"]) == 1
    err = capsys.readouterr().err
    assert (
        err.count("\n") == 1 and "internal error: ZeroDivisionError: a bug" in err and "Traceback" not in err
    )
    [log] = (tmp_path / "logs").iterdir()
    assert str(log) in err and "ZeroDivisionError" in log.read_text() and "Traceback" in log.read_text()
    for debug in (["--debug", "status"], ["status", "--debug"]):
        with pytest.raises(ZeroDivisionError):
            main(debug)
    monkeypatch.setenv("GHVAE_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        main(["status"])
    monkeypatch.setattr(cmd_orchestrator, "status_command", interrupted)
    assert main(["status"]) == 130
    assert capsys.readouterr().err == "ghvae status: interrupted\n"


# Real processes, each a fresh interpreter importing torch: a minute or more on a busy 2-core machine.
SLOW_MACHINE = pytest.mark.timeout(900)


def status_json(runs: Path, run_id: str, capsys: pytest.CaptureFixture) -> dict:
    """`ghvae status RUN --json`, in this process (a fresh interpreter is slow on a busy machine)."""
    from ghvae_cli.main import main

    capsys.readouterr()
    assert main(["status", run_id, "--runs-dir", str(runs), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def start_resume(runs: Path, run_id: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ghvae_cli.main", "resume", run_id, "--runs-dir", str(runs)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@SLOW_MACHINE
def test_a_dead_scheduler_leaves_a_lost_run_whose_resume_adopts_the_live_stage_once(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """kill -9 of the scheduler alone: the stage keeps training; `status` says the run is lost (its job
    still running); `resume` adopts the stage instead of launching it again, then runs its dependants;
    a second resume meanwhile is refused. The orphan is held with SIGSTOP until the resume has adopted
    it, so the test does not depend on how fast this machine is."""
    runs = tmp_path / "runs"
    plan = write_plan(
        tmp_path,
        "orphan",
        stages__steps=60,
        stages__checkpoint_every=20,
        stages__per_module={2: {"steps": 2}},
    )
    submit = start_submit(plan, runs)
    run_id = running_run(runs)
    wait(lambda: jobs_of(runs, run_id)["train-1"]["state"] == "running", what="train-1 to start")
    stage = jobs_of(runs, run_id)["train-1"]
    wait(lambda: (Path(stage["work_dir"]) / "metrics.jsonl").exists(), what="training")
    submit.kill()
    os.killpg(stage["pid"], signal.SIGSTOP)
    submit.communicate(timeout=60)
    status = status_json(runs, run_id, capsys)
    assert status["state"] == "lost"
    assert {j["id"]: j["state"] for j in status["jobs"]}["train-1"] == "running"
    resume = start_resume(runs, run_id)

    def adopted() -> bool:
        with Store(runs).connect() as db:
            row = db.execute("SELECT pid FROM claims WHERE key = ?", (stage["key"],)).fetchone()
        return row is not None and row["pid"] == resume.pid

    wait(adopted, what="resume to adopt the stage")
    assert "is driven by a live scheduler" in refused(["resume", run_id, "--runs-dir", str(runs)], capsys)
    with pytest.raises(GhvaeError, match="driven by another scheduler"):
        Store(runs).acquire_lease(run_id)  # what the scheduler itself takes, atomically
    os.killpg(stage["pid"], signal.SIGCONT)
    _, err = resume.communicate(timeout=900)
    assert resume.returncode == 0, err[-3000:]
    jobs = jobs_of(runs, run_id)
    assert all(j["state"] == "done" for j in jobs.values()) and Store(runs).run(run_id)["state"] == "done"
    assert jobs["train-1"]["pid"] == stage["pid"] and jobs["train-1"]["attempts"] == 1
    assert Path(stage["log_path"]).read_text().count("=== ") == 1, "the adopted stage was launched again"
    assert "adopted its running process" in err


@SLOW_MACHINE
def test_a_dead_scheduler_and_stage_read_as_lost_and_resume_continues_from_the_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(tmp_path, "both", model__modules=1, stages__steps=60, stages__checkpoint_every=5)
    submit = start_submit(plan, runs)
    run_id = running_run(runs)
    wait(lambda: jobs_of(runs, run_id)["train-1"]["state"] == "running", what="train-1 to start")
    stage = jobs_of(runs, run_id)["train-1"]
    work = Path(stage["work_dir"])
    wait(lambda: list((work / "checkpoints").glob("step-*/manifest.json")), what="a checkpoint")
    submit.kill()
    os.killpg(stage["pid"], signal.SIGKILL)
    submit.communicate(timeout=60)
    wait(lambda: not job_process_alive(stage), timeout=30, what="the stage to be gone")
    first = status_json(runs, run_id, capsys)
    time.sleep(1.5)
    again = status_json(runs, run_id, capsys)
    assert first["state"] == again["state"] == "lost"
    [job] = [j for j in again["jobs"] if j["id"] == "train-1"]
    assert job["state"] == "lost"
    assert job["duration_s"] == [j for j in first["jobs"] if j["id"] == "train-1"][0]["duration_s"]
    ghvae("resume", run_id, "--runs-dir", str(runs), timeout=900)
    jobs = jobs_of(runs, run_id)
    assert jobs["train-1"]["state"] == "done" and jobs["train-1"]["attempts"] == 2
    assert json.loads((work / "result.json").read_text())["resumed_from_step"] >= 5


@SLOW_MACHINE
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_a_foreground_submit_stops_its_jobs_and_records_them_cancelled(
    tmp_path: Path, signum: int, code: int
) -> None:
    runs = tmp_path / "runs"
    plan = write_plan(
        tmp_path, "sig", model__modules=1, stages__steps=100000, stages__checkpoint_every=100000
    )
    submit = start_submit(plan, runs)
    run_id = running_run(runs)
    wait(lambda: jobs_of(runs, run_id)["train-1"]["state"] == "running", what="train-1 to start")
    stage = jobs_of(runs, run_id)["train-1"]
    work = Path(stage["work_dir"])
    wait(lambda: (work / "metrics.jsonl").exists(), what="training")
    submit.send_signal(signum)
    _, err = submit.communicate(timeout=600)
    assert submit.returncode == code and "Traceback" not in err, err[-3000:]
    jobs = jobs_of(runs, run_id)
    assert Store(runs).run(run_id)["state"] == "cancelled" and jobs["train-1"]["state"] == "cancelled"
    assert not job_process_alive(stage), "the stage kept running as an orphan"
    assert list((work / "checkpoints").glob("step-*/manifest.json")), "the stage did not checkpoint"


def test_cancel_of_an_ended_run_changes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = tmp_path / "runs"
    store = Store(runs, create=True)
    store.create_run("r", "r", "p.yaml", "{}", {}, "local", [])
    store.set_run("r", state="done", ended=123.0)
    err = refused(["cancel", "r", "--runs-dir", str(runs)], capsys)
    assert "has already ended (done at" in err
    assert (store.run("r")["state"], store.run("r")["ended"]) == ("done", 123.0)


def test_local_jobs_that_share_cores_wait_passively(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ghvae.cores import available_cores
    from orchestrator.backends import LocalBackend

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    argv = [sys.executable, "-c", "import os; print(os.environ.get('OMP_WAIT_POLICY'))"]
    seen = {}
    for parallel in (1, available_cores() + 1):  # one job a machine, or more one-thread jobs than cores
        handle = LocalBackend(parallel).launch(argv, tmp_path / f"log-{parallel}.txt", 1, 0)
        assert handle.process.wait(timeout=60) == 0
        handle.poll()
        seen[parallel] = (tmp_path / f"log-{parallel}.txt").read_text().splitlines()[-1]
    assert seen == {1: "None", available_cores() + 1: "PASSIVE"}


BAD_STAGE_FIELDS = [
    ({"lr": 0}, "lr: Input should be greater than 0"),
    ({"steps": -5}, "steps: Input should be greater than or equal to 0"),
    ({"batch_size": 0}, "batch_size: Input should be greater than or equal to 1"),
    ({"lr_schedule": "linear"}, "lr_schedule: Input should be 'constant' or 'cosine'"),
    ({"stepz": 3}, "stepz: unknown key"),
]


@pytest.mark.parametrize(("bad", "message"), BAD_STAGE_FIELDS)
def test_a_hand_written_stage_config_is_refused_as_a_plan_would_be(
    tmp_path: Path, bad: dict, message: str, capsys: pytest.CaptureFixture
) -> None:
    from ghvae_cli.main import main

    with pytest.raises(PlanError, match=f"stages.{message}"):
        load_plan(write_plan(tmp_path, "bad", **{f"stages__{k}": v for k, v in bad.items()}))
    config = tmp_path / "stage.yaml"
    stage = {"output": str(tmp_path / "out"), "model": {}, "data": {}, **bad}
    config.write_text(yaml.safe_dump(stage))
    assert main(["train-stage", "--config", str(config)]) == 2
    assert f"stage config: {message}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before anything is written


@pytest.mark.parametrize(
    ("kind", "spec", "message"),
    [
        (
            "eval-plan",
            {"model": "oracle", "env": "tabletop-push", "tasks": "t", "trials": 0},
            "trials: Input",
        ),
        ("cache", {"checkpoint": "c", "levels": 1, "data": {}, "dtype": "int8"}, "dtype: Input should be"),
        ("collect", {"out": "o", "episodes": 5, "policy": "wander"}, "policy: Input should be"),
        ("report", {"run": "r"}, "runs_dir: Field required"),
        ("train", {"model": {}, "data": {}, "lr": 0}, "lr: Input should be greater than 0"),
        ("evaluate", {}, "unknown job kind 'evaluate'"),
    ],
)
def test_every_job_kind_validates_its_spec_at_the_door(
    tmp_path: Path, kind: str, spec: dict, message: str, capsys: pytest.CaptureFixture
) -> None:
    from ghvae_cli.main import main

    job = tmp_path / "job.json"
    job.write_text(json.dumps({"kind": kind, "spec": spec, "work_dir": str(tmp_path / "work")}))
    assert main(["run-job", "--job", str(job)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "work" / "result.json").exists()
