import os

import pytest

ARTIFACTS = os.path.join(os.path.dirname(__file__), "..", "artifacts")


@pytest.fixture(scope="session")
def artifacts_dir():
    path = os.path.abspath(ARTIFACTS)
    os.makedirs(path, exist_ok=True)
    return path
