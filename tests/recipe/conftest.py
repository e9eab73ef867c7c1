"""Fixtures of the recipe tests (builders live in recipe_helpers.py)."""

import pytest
from recipe_helpers import tiny_depth_anything

from tokenadapt.models import DepthAdapter


@pytest.fixture
def adapter() -> DepthAdapter:
    return tiny_depth_anything()
