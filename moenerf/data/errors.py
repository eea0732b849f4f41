"""The one error every dataset reader raises for bad data, and its one-line message."""

from __future__ import annotations

from moenerf.text import one_line


class DatasetError(ValueError):
    """Bad data in a dataset folder.  The message is one line naming the file (and frame)."""


def fail(message: str) -> DatasetError:
    """A :class:`DatasetError` whose message is folded onto one line (raise it)."""
    return DatasetError(one_line(message))
