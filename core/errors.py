"""Bad input: the one error type every stage and library raises for it, naming the file, the
item and the reason, and the quoting its messages use."""

from __future__ import annotations

import os


def quote(value: object, limit: int = 80) -> str:
    """repr() of a value for a message, cut to its first `limit` characters when longer (with the
    full length said), so that an error line stays readable whatever the input holds."""
    text = str(value)
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text):,} characters)"


def one_line(text: str) -> str:
    """`text` with its line breaks written as \\n (an input's key or value may hold them)."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


def shorten(text: str, limit: int) -> str:
    """`text` cut in the middle when longer than `limit`: its start and its end (where messages
    put their advice) stay, with how much was left out."""
    if len(text) <= limit:
        return text
    head, tail = (limit * 2) // 3, limit // 3
    return f"{text[:head]} [... {len(text) - head - tail:,} characters ...] {text[-tail:]}"


class InputError(ValueError):
    """Bad input: names the file, the element within it and the reason.

    The message is one short line: an element longer than 120 characters or a reason longer than
    400 is cut in the middle (`shorten`); the attributes keep the full texts. Quote long values
    with `quote()`."""

    ELEMENT_LIMIT, REASON_LIMIT = 120, 400

    def __init__(self, file: str | os.PathLike, element: str, reason: str):
        self.file, self.element, self.reason = str(file), str(element), str(reason)
        element, reason = one_line(self.element), one_line(self.reason)
        super().__init__(f"{file}: {shorten(element, self.ELEMENT_LIMIT)}: {shorten(reason, self.REASON_LIMIT)}")
