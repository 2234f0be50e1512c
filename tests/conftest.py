"""Shared test configuration: no progress bars, hypothesis without deadlines."""

import os

from hypothesis import settings

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")

settings.register_profile("solargonio", deadline=None, max_examples=40, derandomize=True)
settings.load_profile("solargonio")
