"""Fixtures of the client tests (helpers in client_helpers.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from client_helpers import H_01


@pytest.fixture(scope="session")
def synthetic_pair():
    """(image0, image1, H): 320 x 240 gray texture and its warp, image1(H x) = image0(x)."""
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 1.5)
    a = cv2.normalize(a, None, 0, 255, cv2.NORM_MINMAX)
    return a, cv2.warpPerspective(a, H_01, (320, 240)), H_01
