"""Fixtures of tests/kinemetric/learn/; the helpers they use live in helpers.py."""

from __future__ import annotations

import pytest

from tests.kinemetric.learn.helpers import hide_labels, vgpd_like


@pytest.fixture
def semi_data():
    X, classes = vgpd_like()
    y = hide_labels(classes, labeled_classes=[0, 1, 2, 3])
    return X, y, classes
