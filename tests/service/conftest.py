"""Fixtures of the service tests (helpers in service_helpers.py)."""

from __future__ import annotations

import cv2
import pytest

from service_helpers import H_01, texture


@pytest.fixture(scope="session")
def synthetic_pair():
    """(image0, image1, H) uint8 gray 320 x 240, image1(H x) = image0(x)."""
    a = texture()
    b = cv2.warpPerspective(a, H_01, (a.shape[1], a.shape[0]))
    return a, b, H_01
