"""Fixtures shared by several test modules."""

from __future__ import annotations

import shutil

import pytest

# torchvision (which loads triton's LLVM) and MuJoCo's EGL backend before any test makes a pyrender
# EGL context (Mesa's llvmpipe, another LLVM): imported into a process that has one (a render test
# before a model or robot test), they crash it with a segmentation fault.
import torchvision  # noqa: F401,E402  isort: skip

import datagen.ik  # noqa: F401,E402  isort: skip


@pytest.fixture
def one_thread():
    """One intra-op thread: on shared cores OpenMP's spinning threads slow steps down ~10x."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def ci_subset(tmp_path_factory, worker_id):
    """A copy of the project after `dvc exp run` of the CI configuration (pipeline_repo.QUICK), made
    once per test session: the first test process to ask builds it, under a lock, and the others
    (pytest -n) wait for it and read the same copy. Its readers leave it as it is; a test that
    changes a project starts from pipeline_repo.copy_repo of it."""
    import fcntl

    from tests.fixtures.pipeline_repo import dvc, make_repo, quick_args, shared_cache

    session_tmp = tmp_path_factory.getbasetemp()
    if worker_id != "master":  # each xdist worker has its own basetemp under the session's
        session_tmp = session_tmp.parent
    root, done = session_tmp / "ci_subset", session_tmp / "ci_subset.done"
    with open(session_tmp / "ci_subset.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            shutil.rmtree(root, ignore_errors=True)  # a build that failed in another process
            root.mkdir()
            make_repo(root)
            shared_cache(root, session_tmp)
            dvc(root, "exp", "run", *quick_args())
            done.touch()
    return root


# The readers of the CI subset that take longest, first among them (measured alone: the experiments
# study ~5 min, the fresh clone ~5, the incremental tests ~3), so that the two processes end together.
LONGEST_READERS = ("study",)


def pytest_collection_modifyitems(config, items):
    """The tests in xdist group "ci_subset" (they build the CI subset) first, the other tests that
    read it last, so that with pytest -n (and --no-loadscope-reorder, pyproject.toml) one process
    builds it while the others run the rest, and no process waits for it."""

    def order(item) -> int:
        marker = item.get_closest_marker("xdist_group")
        group = marker.args[0] if marker is not None and marker.args else None
        if group == "ci_subset":
            return 0
        if "ci_subset" not in item.fixturenames:
            return 1
        return 2 if group in LONGEST_READERS else 3

    items.sort(key=order)  # stable: the order within each part is pytest's
