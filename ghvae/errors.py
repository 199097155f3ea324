"""User-facing errors: each names the problem and the fix; the CLI prints them without a traceback."""

import dataclasses
from collections.abc import Iterable
from typing import Any


class GhvaeError(Exception):
    """Bad input or a state the user can fix (a missing key, a corrupt file, a malformed plan)."""


class CheckpointError(GhvaeError):
    """A checkpoint is missing, corrupt or does not match the model it is loaded into."""


class DataError(GhvaeError):
    """A dataset lacks what was asked of it (a key, enough frames, the right action width)."""


class NonFiniteLossError(GhvaeError):
    """Training produced a NaN or infinite loss; the last good checkpoint is kept."""


def check_known_fields(cls: type, data: dict[str, Any], where: str, also: Iterable[str] = ()) -> None:
    """Refuse keys of `data` that are not fields of dataclass `cls` (a typo would otherwise be ignored
    or fail as an opaque TypeError), naming them and the known ones."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known - set(also)
    if unknown:
        raise GhvaeError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
