"""Fixtures of the red-team tests: the builders beside this file and the recipe tests' (tests/recipe)."""

import sys
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent / "recipe"))  # recipe_helpers
sys.path.insert(0, str(HERE))  # reliability_helpers
