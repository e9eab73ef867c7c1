"""Fixtures of the recipe tests (builders live in recipe_helpers.py)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # the test helpers beside this file

from recipe_helpers import tiny_depth_anything

from tokenadapt.models import DepthAdapter


@pytest.fixture
def adapter() -> DepthAdapter:
    return tiny_depth_anything()
