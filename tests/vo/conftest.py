"""Shared fixtures for the VO tests (helpers live in vo_testlib.py)."""
import cv2
import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_cv_thread():
    cv2.setNumThreads(1)
