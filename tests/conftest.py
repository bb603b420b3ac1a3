"""Fixtures shared by several test modules."""

from __future__ import annotations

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
def ci_subset(tmp_path_factory):
    """A copy of the project after `dvc exp run` of the CI configuration (pipeline_repo.QUICK),
    once per test process, for the modules that read it and leave it as it is (mark them
    xdist_group "dvc", so that they share one worker's copy and DVC cache)."""
    from tests.fixtures.pipeline_repo import dvc, make_repo, quick_args, shared_cache

    root = make_repo(tmp_path_factory.mktemp("pipeline"))
    shared_cache(root, tmp_path_factory)  # stages another module already ran come from the run cache
    dvc(root, "exp", "run", *quick_args())
    return root
