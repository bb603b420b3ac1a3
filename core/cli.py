"""How every command (stage, tool) ends: bad input as its one line and status 1, an interruption
(Ctrl-C, SIGTERM) as its one line and 128 + the signal's number, no traceback."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

from core.errors import InputError
from core.files import sweep_stale_temps
from core.log import get_logger


class Interrupted(BaseException):
    """A stop signal (SIGTERM) turned into an exception, so that the `finally` blocks of atomic
    writes run and the stage ends like after Ctrl-C (KeyboardInterrupt)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextmanager
def stop_signals_raise() -> Iterator[None]:
    """While inside: SIGTERM raises Interrupted (SIGINT raises KeyboardInterrupt as always)."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    except ValueError:  # not the main thread: leave the signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def stage_main(stage: str, main: Callable[[], int | None]) -> None:
    """Run a stage's `main` and exit with its status: bad input (an InputError, bad params
    included) ends it with its one line in the stage's log and status 1, an interruption (SIGINT,
    SIGTERM) with one line and status 130 or 143, both without a traceback. First the temporary
    files of dead writers in .dvc/tmp/atomic are removed (a killed run of any stage)."""
    log = get_logger(stage)
    try:
        with stop_signals_raise():
            for stale in sweep_stale_temps():
                log.info("removed %s, left by a writer that is gone", stale)
            status = main()
    except InputError as e:
        log.error("%s", e)
        raise SystemExit(1) from None
    except (KeyboardInterrupt, Interrupted) as e:
        signum = e.signum if isinstance(e, Interrupted) else int(signal.SIGINT)
        name = signal.Signals(signum).name
        log.error("stopped by %s: the writes it completed are kept, none is left half-written", name)
        raise SystemExit(128 + signum) from None
    raise SystemExit(status or 0)
