"""One-line messages: what every layer puts in errors, MLflow tags and job records."""

from __future__ import annotations


def one_line(message: object) -> str:
    """``message`` as text on one line (runs of whitespace, newlines included, become one space)."""
    return " ".join(str(message).split())


def exception_line(exc: BaseException, limit: int = 1000) -> str:
    """``"TypeName: first line of the message"``, at most ``limit`` characters."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:limit]
