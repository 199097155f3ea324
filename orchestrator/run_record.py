"""A run's record, run.json: which model a run directory stands for, so `ghvae eval` takes a run too.

The scheduler writes run.json when it records a run and `ghvae finetune` repoints its "final_model"; the
library only ever sees the checkpoint directory this resolves to.
"""

from __future__ import annotations

import json
from pathlib import Path

from ghvae.errors import CheckpointError, GhvaeError


def resolve_checkpoint(path: str | Path) -> Path:
    """CKPT (a directory with manifest.json) or RUN (a directory whose run.json names "final_model")."""
    path = Path(path)
    if (path / "manifest.json").is_file():
        return path
    run_file = path / "run.json"
    if run_file.is_file():
        try:
            run = json.loads(run_file.read_text())
        except json.JSONDecodeError as error:
            raise GhvaeError(f"{run_file} is not valid JSON ({error}); the run record is corrupt") from None
        final = run.get("final_model") if isinstance(run, dict) else None
        if not final:
            raise GhvaeError(
                f'{run_file} has no "final_model": the run has not finished training; wait for it or '
                "pass a stage's checkpoint directory (…/model) instead"
            )
        model = Path(final) if Path(final).is_absolute() else path / final
        if not (model / "manifest.json").is_file():
            raise CheckpointError(f"{run_file} names final_model {final!r}, but {model} is not a checkpoint")
        return model
    if not path.exists():
        raise GhvaeError(f"{path} does not exist: give a checkpoint directory or a run directory")
    raise GhvaeError(
        f"{path} is neither a checkpoint (no manifest.json) nor a run (no run.json); give a stage's "
        "model/ directory or a run directory"
    )
