"""User-facing errors: each names the problem and the fix; the CLI prints them without a traceback."""


class GhvaeError(Exception):
    """Bad input or a state the user can fix (a missing key, a corrupt file, a malformed plan)."""


class CheckpointError(GhvaeError):
    """A checkpoint is missing, corrupt or does not match the model it is loaded into."""


class DataError(GhvaeError):
    """A dataset lacks what was asked of it (a key, enough frames, the right action width)."""


class NonFiniteLossError(GhvaeError):
    """Training produced a NaN or infinite loss; the last good checkpoint is kept."""
