import os
import pathlib

import pytest
import torch

# The tests share the commands' cache ($HUMANFIELD_CACHE_DIR, default ~/.cache/humanfield):
# scripts/install.sh builds the Anny body models and warp's kernels into it once
# (scripts/warm_cache.py, ~2 min), so no test pays for the build.
ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def body_model():
    from humanfield.body import load_body_model

    return load_body_model()


@pytest.fixture(scope="session")
def neutral_output(body_model):
    with torch.no_grad():
        return body_model(body_model.neutral_params())


@pytest.fixture(scope="session")
def posed_output(body_model):
    from humanfield.body import sample_bodies

    with torch.no_grad():
        return body_model(sample_bodies(body_model, 1, seed=3))


# Under pytest-xdist (the README's `-n 2`), each worker keeps to one torch thread: two workers
# on two cores, instead of four threads fighting over them.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
