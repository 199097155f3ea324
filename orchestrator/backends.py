"""Where job processes run: `local` (a subprocess each) or `ray` (a Ray task each, on a cluster).

Both run the same command line for a job; a stage with several processes runs under torchrun.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from ghvae.cores import available_cores
from ghvae.errors import GhvaeError

# What a job process's exit code tells the scheduler (besides 0 done, 2 a user error, else a crash).
EXIT_CANCELLED = 3  # stopped at a checkpoint; resume continues it
EXIT_INVALID_INPUT = 4  # an input it depends on (a feature cache) is invalid; the scheduler rebuilds it


def job_argv(kind: str, job_file: Path, processes: int = 1) -> list[str]:
    """The worker command for a job: `ghvae run-job`, under torchrun when a stage has several processes."""
    worker = ["-m", "ghvae_cli.main", "run-job", "--job", str(job_file)]
    if processes > 1 and kind in ("train", "finetune"):
        return [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            str(processes),
            *worker,
        ]
    return [sys.executable, *worker]


def job_env(cpus: float, shares_cores: bool = False) -> dict[str, str]:
    """The job's environment: its CPU share as its thread count (oversubscribed oneDNN threads crawl).

    `shares_cores`: jobs running at once ask for more threads than the machine has cores, so OpenMP
    threads sleep instead of spinning while they wait: two 2-thread training loops on 2 cores took 7.3 s
    a step each spinning (libgomp's default) and 1.0 s passive, against 0.44 s (passive 0.49) alone.
    """
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(max(1, int(cpus)))
    if shares_cores:
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("MUJOCO_GL", "egl")
    env["PYTHONUNBUFFERED"] = "1"
    env["GHVAE_DEBUG"] = "1"  # an internal error's traceback goes to the job's log
    repo = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Handle(Protocol):
    pid: int | None

    def poll(self) -> int | None: ...
    def terminate(self) -> None: ...


class Backend(Protocol):
    name: str

    def launch(self, argv: list[str], log_path: Path, cpus: float, gpus: float) -> Handle: ...
    def close(self) -> None: ...


@dataclass
class LocalHandle:
    process: subprocess.Popen
    log: Any

    @property
    def pid(self) -> int:
        return self.process.pid

    def poll(self) -> int | None:
        code = self.process.poll()
        if code is not None and not self.log.closed:
            self.log.close()
        return code

    def terminate(self) -> None:
        """SIGTERM the job's process group: a stage checkpoints and exits 3."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGTERM)


class LocalBackend:
    name = "local"

    def __init__(self, max_parallel: int = 1) -> None:
        self.max_parallel = max_parallel  # jobs that may run at once on this machine

    def launch(self, argv: list[str], log_path: Path, cpus: float, gpus: float) -> LocalHandle:
        log = open(log_path, "a")  # noqa: SIM115 (closed when the process is reaped)
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
        log.flush()
        env = job_env(cpus, shares_cores=self.max_parallel * max(1, int(cpus)) > available_cores())
        process = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        return LocalHandle(process, log)

    def close(self) -> None:
        pass


def _run_on_node(argv: list[str], log_path: str, env: dict[str, str]) -> int:
    """Runs inside a Ray task: the job's process on that node, its log on the shared runs directory."""
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} [ray] {' '.join(argv)}\n")
        log.flush()
        process = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        try:
            return process.wait()
        except KeyboardInterrupt:  # ray.cancel: let the stage checkpoint and stop
            os.killpg(process.pid, signal.SIGTERM)
            return process.wait()


@dataclass
class RayHandle:
    ref: Any
    pid: int | None = None
    _code: int | None = None

    def poll(self) -> int | None:
        import ray

        if self._code is None:
            ready, _ = ray.wait([self.ref], timeout=0)
            if ready:
                try:
                    self._code = int(ray.get(self.ref))
                except ray.exceptions.TaskCancelledError:
                    self._code = 3
                except ray.exceptions.RayError as error:
                    print(f"ray task failed: {error}", file=sys.stderr)
                    self._code = 1
        return self._code

    def terminate(self) -> None:
        import ray

        ray.cancel(self.ref, force=False)


class RayBackend:
    """Jobs as Ray tasks with the plan's CPU/GPU needs. The runs directory must be shared storage."""

    name = "ray"

    def __init__(self, address: str | None) -> None:
        import ray

        check_backend("ray", address)
        try:
            ray.init(address=address, logging_level="ERROR", log_to_driver=False)
        except Exception as error:  # ray raises ConnectionError, RuntimeError, ValueError...
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise GhvaeError(
                f"cannot connect to the Ray cluster at {address}: {first} (is RAY_AUTH_TOKEN the cluster's?)"
            ) from None
        self._remote = ray.remote(_run_on_node)

    def launch(self, argv: list[str], log_path: Path, cpus: float, gpus: float) -> RayHandle:
        options = {"num_cpus": cpus, "num_gpus": gpus, "max_retries": 0}
        return RayHandle(self._remote.options(**options).remote(argv, str(log_path), job_env(cpus)))

    def close(self) -> None:
        import ray

        ray.shutdown()


def check_backend(name: str, address: str | None, timeout: float = 5.0) -> None:
    """Refuse a Ray backend without an address, or with one where nothing listens (ray.init would hang)."""
    if name != "ray":
        return
    if not address:
        raise GhvaeError(
            "the ray backend needs --address (e.g. 127.0.0.1:6379) of a running Ray cluster, "
            "or resources.address in the plan"
        )
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise GhvaeError(f"Ray address {address!r} is not HOST:PORT (e.g. 127.0.0.1:6379)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as error:
        raise GhvaeError(
            f"nothing answers at Ray address {address} ({error.strerror or error}); start the cluster "
            "(`ray start --head`) or fix --address"
        ) from None


def make_backend(name: str, address: str | None, max_parallel: int = 1) -> Backend:
    return RayBackend(address) if name == "ray" else LocalBackend(max_parallel)
