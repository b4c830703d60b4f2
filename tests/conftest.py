"""Shared test settings and fixtures: hypothesis runs derandomized in CI so a run is reproducible from its
commit; ``ur10`` is the shipped UR10 profile (module-scoped in each test module)."""
import os

import pytest
from hypothesis import settings

from vsgate.profile import load_profile

settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture(scope="module")
def ur10():
    return load_profile("ur10")
