"""Stage logging: `[stage] message` lines on stderr and the wall time of a stage."""

from __future__ import annotations

import logging
import time


def get_logger(stage: str) -> logging.Logger:
    """A logger that prints `[stage] message` to stderr once per process."""
    logger = logging.getLogger(f"pipeline.{stage}")
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(f"[{stage}] %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False
    return logger


class Stopwatch:
    """Wall time since construction, for the stages' closing log line."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start
