"""DVC driven from Python: queue the studies' experiments, start the queue and wait for it, list
the experiments of the current commit."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.log import Stopwatch, get_logger
from tools.experiments.exp_show import ExpResult, parse_exp_show
from tools.experiments.studies import STAGE, ExpSpec

ACTIVE_STATES = ("queued", "running")
SHOW_TIMEOUT_S = 120.0  # `dvc exp show` was seen to deadlock (a futex wait) while the queue worked


def dvc(
    *args: str, cwd: Path = Path("."), check: bool = True, timeout_s: float | None = None
) -> subprocess.CompletedProcess:
    """`dvc <args>` with this interpreter's DVC, output captured; a call past `timeout_s` is killed
    and raised as RuntimeError."""
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "dvc", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"ERROR: dvc {' '.join(args)} did not answer within {timeout_s:.0f} s (killed)") from e
    if check and proc.returncode != 0:
        raise RuntimeError(
            f"dvc {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    return proc


def queue(specs: Sequence[ExpSpec], cwd: Path = Path("."), force: bool = False) -> None:
    """`dvc exp run --queue -n <name> -S ...` for every spec."""
    log = get_logger(STAGE)
    for spec in specs:
        args = ["exp", "run", "--queue", "-n", spec.name, *(["-f"] if force else [])]
        dvc(*args, *[a for kv in spec.overrides for a in ("-S", kv)], cwd=cwd)
        log.info(f"queued {spec.name}: {' '.join(spec.overrides)}")


def show(cwd: Path = Path(".")) -> list[ExpResult]:
    """Every experiment of the current commit, with its params and metrics."""
    return parse_exp_show(json.loads(dvc("exp", "show", "--json", cwd=cwd, timeout_s=SHOW_TIMEOUT_S).stdout))


def _show_retrying(cwd: Path, poll_s: float, log: Any, tries: int = 6) -> list[ExpResult]:
    """show(), retried: `dvc exp show` can fail on a run-info file a worker is just replacing,
    and was seen to hang (killed after SHOW_TIMEOUT_S, then retried)."""
    for attempt in range(1, tries + 1):
        try:
            return show(cwd)
        except RuntimeError as e:
            if attempt == tries:
                raise
            lines = str(e).strip().splitlines()
            why = next((line for line in lines if line.startswith("ERROR")), lines[-1])
            log.info(
                f"dvc exp show failed while the queue changes state (try {attempt}/{tries}), retrying: {why[:200]}"
            )
            time.sleep(poll_s)
    raise AssertionError("unreachable")


def run_queue(jobs: int, cwd: Path = Path("."), poll_s: float = 5.0, timeout_s: float | None = None) -> list[ExpResult]:
    """`dvc queue start -j jobs`, then wait until nothing is queued or running; a failed
    experiment is an error naming it (its log: `dvc queue logs <name>`)."""
    log = get_logger(STAGE)
    watch = Stopwatch()
    if jobs < 1:
        raise InputError("command line", f"--jobs {jobs}", "need at least one worker")
    pending = [e.name for e in show(cwd) if e.state in ACTIVE_STATES]
    if not pending:
        log.info("nothing queued")
        return []
    log.info(f"{len(pending)} experiment(s) to run with {jobs} worker(s): {', '.join(pending)}")
    # The detached workers inherit the starter's stdout/stderr: a file, not a pipe, or reading
    # the starter's output would wait for the workers to end.
    with tempfile.TemporaryFile("w+") as out:
        rc = subprocess.call(
            [sys.executable, "-m", "dvc", "queue", "start", "-j", str(jobs)],
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        out.seek(0)
        started = out.read().strip()
    if rc != 0:
        raise RuntimeError(f"dvc queue start -j {jobs} failed ({rc}): {started}")
    log.info(started)
    done: set[str] = set()
    absent = dict.fromkeys(pending, 0)  # consecutive polls without the experiment (mid-commit, or removed)
    while True:
        exps = {e.name: e for e in _show_retrying(cwd, poll_s, log) if e.name in pending}
        for name in pending:
            absent[name] = 0 if name in exps else absent[name] + 1
        for name, e in exps.items():
            if e.state not in ACTIVE_STATES and name not in done:
                done.add(name)
                log.info(f"{name}: {e.state} ({len(done)}/{len(pending)}, {watch.seconds:.0f} s)")
        missing = [n for n in pending if absent[n] >= 6]
        active = [n for n in pending if n not in missing and (n not in exps or exps[n].state in ACTIVE_STATES)]
        if not active:
            break
        if timeout_s is not None and watch.seconds > timeout_s:
            raise TimeoutError(f"queue still running after {timeout_s:.0f} s: {active}")
        time.sleep(poll_s)
    failed = [n for n, e in exps.items() if e.state != "success"]
    if failed or missing:
        raise RuntimeError(f"experiments failed: {failed + missing}; see `dvc queue logs <name>`")
    log.info(f"ran {len(exps)} experiment(s) in {watch.seconds:.0f} s")
    return list(exps.values())
