"""How every command (stage, tool) ends: bad input as its one line and status 1, no traceback."""

from __future__ import annotations

from collections.abc import Callable

from core.errors import InputError
from core.log import get_logger


def stage_main(stage: str, main: Callable[[], int | None]) -> None:
    """Run a stage's `main` and exit with its status: bad input (an InputError, bad params
    included) ends it with its one line in the stage's log and status 1, without a traceback."""
    try:
        status = main()
    except InputError as e:
        get_logger(stage).error("%s", e)
        raise SystemExit(1) from None
    raise SystemExit(status or 0)
