"""Shared fixtures: one small real dataset from the sim, collected once per test session."""
import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(2)


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory):
    """A dataset file of 8 expert episodes of the `single` suite (about 500 annotated steps)."""
    import data
    path = str(tmp_path_factory.mktemp("data") / "single.npz")
    data.save_dataset(path, data.collect("single", 8, seed_start=0, verbose=False), "single")
    return path
