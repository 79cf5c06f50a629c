"""Project exceptions: each carries what a user needs to act on it."""

from __future__ import annotations

from typing import Any


class TdscrError(Exception):
    """Base class of every error this package raises on purpose."""


class DescriptionError(TdscrError):
    """A catheter, plant or task file is malformed: names the file, the key and the problem."""

    def __init__(self, path: str, key: str, problem: str):
        self.path, self.key, self.problem = str(path), key, problem
        where = "" if key in ("", "-") else f" key '{key}':"  # "-": the file as a whole
        super().__init__(f"{path}:{where} {problem}")


class DataError(TdscrError):
    """Measured data (CSV or recording) cannot be used as it is."""


class InputError(TdscrError):
    """A numeric input is not finite or outside what the model accepts."""


class SolverError(TdscrError):
    """A numerical solver failed; carries the problem and the solver's answer for inspection."""

    def __init__(self, message: str, problem: Any = None, answer: Any = None):
        self.problem, self.answer = problem, answer
        super().__init__(message)


class UnreachableError(TdscrError):
    """A target lies outside the workspace; `closest` holds the closest reachable result."""

    def __init__(self, message: str, closest: Any = None):
        self.closest = closest
        super().__init__(message)


class ActuatorError(TdscrError):
    """The actuator's backend failed (its ``send``/``read`` raised): the safety layer stops commanding it."""
