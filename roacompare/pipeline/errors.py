"""The pipeline's two errors: a malformed spec and a run that cannot go on."""

from __future__ import annotations

__all__ = ["SpecError", "RunnerError"]


class SpecError(ValueError):
    """A malformed experiment spec: the message names the file, the key and what was expected."""


class RunnerError(RuntimeError):
    """The runner refuses to proceed (mixed results, unreachable scheduler, ...)."""
