"""Synthetic poses on the 15-joint canonical tree, for the feature tests.

Shared by the tests of this folder (imported from here, never from the conftest)."""

from __future__ import annotations

import numpy as np

# ARCHITECTURE.md "Canonical skeleton" (kept here so these tests do not depend on the parsers).
PARENTS = (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)


# Rest offsets from the parent (metres, Y-up, the person facing +z, left = +x).
REST_OFFSETS = np.array(
    [
        [0.0, 0.95, 0.0],  # root (absolute)
        [0.0, 0.50, 0.0],  # neck
        [0.0, 0.22, 0.0],  # head
        [0.18, 0.0, 0.0],  # lsho
        [0.28, 0.0, 0.0],  # lelb
        [0.25, 0.0, 0.0],  # lwri
        [-0.18, 0.0, 0.0],  # rsho
        [-0.28, 0.0, 0.0],  # relb
        [-0.25, 0.0, 0.0],  # rwri
        [0.10, -0.05, 0.0],  # lhip
        [0.0, -0.42, 0.0],  # lknee
        [0.0, -0.42, 0.0],  # lank
        [-0.10, -0.05, 0.0],  # rhip
        [0.0, -0.42, 0.0],  # rknee
        [0.0, -0.42, 0.0],  # rank
    ]
)


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    """A rotation matrix about a random axis by an angle up to ``max_angle``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotation(axis, rng.uniform(-max_angle, max_angle))


def rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix (right-handed) about ``axis`` by ``angle`` radians."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def random_poses(rng: np.random.Generator, n_frames: int, bend: float = 0.8) -> np.ndarray:
    """Forward kinematics of random local rotations on the canonical tree.

    Returns positions of shape (n_frames, 15, 3) with constant bone lengths, a random heading,
    a random horizontal position and joints bent by up to ``bend`` radians.
    """
    out = np.zeros((n_frames, 15, 3))
    for t in range(n_frames):
        glob = [None] * 15
        yaw = rotation([0, 1, 0], rng.uniform(-np.pi, np.pi))
        for j, parent in enumerate(PARENTS):
            local = random_rotation(rng, bend)
            if parent < 0:
                glob[j] = yaw @ rotation([1, 0, 0], rng.uniform(-0.2, 0.2))
                out[t, j] = REST_OFFSETS[0] + [rng.uniform(-3, 3), 0.0, rng.uniform(-3, 3)]
            else:
                glob[j] = glob[parent] @ local
                out[t, j] = out[t, parent] + glob[parent] @ REST_OFFSETS[j]
    return out
