"""Shared cameras for the fisheye tests."""

import pytest

cv2 = pytest.importorskip("cv2")  # test-only dependency (the dev extra)
