"""Errors that name the file and the problem."""

from __future__ import annotations

from pathlib import Path


class KeygnetError(Exception):
    """Base class of every error this package raises on purpose."""


class DataError(KeygnetError):
    """Bad input data: names the offending file (or record) and what is wrong with it."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):
        # Rebuilt from its two fields, so that an error raised in a worker process (bench --workers, the parallel
        # selection) reaches the parent as itself, not as a broken pool.
        return (type(self), (self.path, self.problem))


class ConfigError(KeygnetError, ValueError):
    """An invalid option or configuration value: names the field (or flag), the value and the allowed range.

    Also a ValueError, so that code written against the range checks of configs keeps catching them."""
