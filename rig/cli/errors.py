"""The user error of the ``rig`` command: one line on stderr, exit status 2."""

from __future__ import annotations

__all__ = ["CommandError"]


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""
