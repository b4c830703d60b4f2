"""Test-suite settings: hypothesis runs derandomized in CI so a run is reproducible from its commit."""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
