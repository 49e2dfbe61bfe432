"""The errors the experiments report to a user as one line naming the problem and what to do (the
``auv-marl`` command prints them without a traceback, exit 1): each is a :class:`ReportedError`."""

from __future__ import annotations

__all__ = ["ReportedError", "PathError", "SweepLocked", "JournalError", "CheckpointError"]


class ReportedError(Exception):
    """A problem with the user's input or files, stated so that the message is enough to act on."""


class PathError(ReportedError, ValueError):
    """A path that would leave its directory, or write into an installed package."""


class SweepLocked(ReportedError, RuntimeError):
    """Another sweep (or the workers of a killed one) still runs on the directory."""


class JournalError(ReportedError, ValueError):
    """A tuning study's journal that cannot be resumed: damaged, or of another study or code."""


class CheckpointError(ReportedError, ValueError):
    """A training checkpoint that cannot be resumed from: damaged, of another format, or refused."""
