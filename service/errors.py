"""The one error a request check raises: the field at fault and why (the API answers 422)."""

from __future__ import annotations


class RequestInvalid(ValueError):
    def __init__(self, field: str, reason: str, loc: tuple[str | int, ...] = ()):
        self.field, self.reason, self.loc = field, reason, loc
        super().__init__(f"{field}: {reason}")
