"""Errors a user can act on.

``train.py`` and ``evaluate.py`` print these as one line (no traceback) and exit non-zero.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: a problem file, a config value, a checkpoint path."""


class ProblemError(UserError):
    """A problem definition that fails validation.

    ``array`` names the offending array and ``index`` the first offending state, so the
    message says exactly where to look.
    """

    def __init__(self, array: str, message: str, index: int | None = None):
        self.array = array
        self.index = index
        where = f"{array}[{index}]" if index is not None else array
        super().__init__(f"invalid problem: {where}: {message}")


class ConfigError(UserError):
    """A config value that is well-typed but out of range, or a combination that makes no sense."""


class StateMismatchError(UserError):
    """A checkpoint's state does not fit the trainer built for it; ``detail`` says where."""

    def __init__(self, message: str, detail: str = ""):
        super().__init__(message)
        self.detail = detail


class DeviceUnavailableError(UserError):
    """A device the trainer could use but this machine does not have (device=cuda without a
    visible GPU): the input is fine, the machine is not, hence its own exit status."""

    exit_status = 1


class NonFiniteError(RuntimeError):
    """Training produced a NaN/inf; the last good checkpoint is kept."""


class SimulationError(UserError):
    """The simulator diverged at the problem's settings (e.g. a timestep too large for the speeds
    reached): said in one line, with what to change, instead of a silently wrong transition."""
