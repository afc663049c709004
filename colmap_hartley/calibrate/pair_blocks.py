"""Normal equations of least squares over pairs: each observation measures two unknowns (numpy only).

The pooling of the focal lengths (`focal_fit.fit_focals`) and of the lens parameters
(`distortion_pool.pool`) are both generalised least squares in which pair p measures the 2-vector
(theta[a_p], theta[b_p]) with a 2 x 2 information matrix. Summed block by block, their normal
equations cost time linear in the pairs; a dense design matrix [P, 2, G] made them cubic in the
images (docs/scaling.md).
"""

from __future__ import annotations

import numpy as np

__all__ = ["normal_equations", "at_slots"]


def normal_equations(slot: np.ndarray, M: np.ndarray, y: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """H [size, size] and g [size] of sum_p (A_p theta - d_p)^T M_p (A_p theta - d_p), where A_p
    [2, size] puts the unknown slot[p, i] in row i (slot -1: a known value, whose contribution the
    caller has taken out of d_p), M_p [P, 2, 2] the (weighted) information and y_p = M_p d_p [P, 2]."""
    H, g = np.zeros((size, size)), np.zeros(size)
    free = slot >= 0
    for i in (0, 1):
        np.add.at(g, slot[free[:, i], i], y[free[:, i], i])
        for j in (0, 1):
            both = free[:, i] & free[:, j]
            np.add.at(H, (slot[both, i], slot[both, j]), M[both, i, j])
    return H, g


def at_slots(slot: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """A_p theta for every pair [P, 2]: the unknowns at the pairs' slots, 0 where a slot is -1."""
    return np.where(slot >= 0, theta[np.maximum(slot, 0)], 0.0)
