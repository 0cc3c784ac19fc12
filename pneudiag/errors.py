"""Exceptions that cross the library/CLI boundary, and the exit codes they map to.

One place (`pneudiag.cli`) turns these into one-line messages and exit codes
(CONTRACT.md §4); the library never calls ``sys.exit``.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_INPUT_ERROR = 3
EXIT_INTERRUPTED = 130


class PneudiagError(Exception):
    """Base class: a problem a user can act on, with a one-line message."""

    exit_code = EXIT_USAGE


class UsageError(PneudiagError):
    """Bad arguments."""


class RigError(PneudiagError):
    """An unusable rig file: unknown key, missing unit, impossible value."""

    def __init__(self, path: str, key: str | None, problem: str):
        self.path, self.key, self.problem = path, key, problem
        where = f"{path}: {key}: " if key else f"{path}: "
        super().__init__(where + problem)


class RulesError(PneudiagError):
    """An unusable rules file."""

    def __init__(self, path: str, where: str | None, problem: str):
        self.path, self.where, self.problem = path, where, problem
        loc = f"{path}: {where}: " if where else f"{path}: "
        super().__init__(loc + problem)


class LogError(PneudiagError):
    """A log that cannot be read or analysed. Names the file and where in it."""

    exit_code = EXIT_INPUT_ERROR

    def __init__(self, path: str, where: str | None, problem: str):
        self.path, self.where, self.problem = str(path), where, problem
        loc = f"{path}: {where}: " if where else f"{path}: "
        super().__init__(loc + problem)

