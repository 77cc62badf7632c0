"""Shared fixtures: one small real dataset from the sim, collected once per test process.

The suite runs on two pytest-xdist workers (pytest.ini: `-n 2 --dist loadgroup`). A test file whose tests share an
expensive module fixture (a trained stage, the quick pipeline, the torchrun runs) is one xdist group, so that one
worker trains it once. xdist hands out the biggest groups first (it orders its work by size), one to each worker;
the short tests go to whichever worker is nearly done. In tests/test_stages.py only the tests that use its trained
stages (the fixtures stage1_run and stage2_run) form the group; its other tests train their own short runs and go to
either worker (pytest_collection_modifyitems below)."""
import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

if os.environ.get("PYTEST_XDIST_WORKER"):
    # the workers share the machine's cores: each caps torch at its share, whatever a script under test asks for (on
    # 2 cores a Stage I step takes 130-156 ms with 1 thread and 118-134 with 2, so two workers of one thread each do
    # nearly twice the work of one with two)
    _share = max(1, (os.cpu_count() or 2) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "2")))
    _set_num_threads = torch.set_num_threads
    torch.set_num_threads = lambda n: _set_num_threads(max(1, min(int(n), _share)))
torch.set_num_threads(2)


TRAINED_STAGES = {"stage1_run", "stage2_run"}   # module fixtures of tests/test_stages.py: about 100 s of training


def pytest_collection_modifyitems(items):
    """a test that uses a trained stage goes to the worker that trains it, once (the xdist group "stages")"""
    for item in items:
        if TRAINED_STAGES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group("stages"))


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory):
    """A dataset file of 8 expert episodes of the `single` suite (about 500 annotated steps)."""
    import data
    path = str(tmp_path_factory.mktemp("data") / "single.npz")
    data.save_dataset(path, data.collect("single", 8, seed_start=0, verbose=False), "single")
    return path
