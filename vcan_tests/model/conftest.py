"""Reference models for the model tests: a Hermite-cubic finite-element beam.

The finite-element model is an independent route to beam frequencies (no
transcendental equation, no modal expansion): it is used to check the
tip-body and hub-inertia frequency equations.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import scipy.linalg


def fe_beam_frequencies(length: float, ei: float, rho: float, n_elements: int = 120, *,
                        root: str = "clamped", hub_inertia: float = 0.0,
                        payload_mass: float = 0.0, payload_inertia: float = 0.0) -> np.ndarray:
    """Natural frequencies (rad/s, ascending, rigid-body zero dropped) of a uniform beam.

    Hermite cubic elements with consistent mass; nodal DOFs (w, w').  ``root`` is
    ``"clamped"`` (w = w' = 0 at x = 0) or ``"hub"`` (w = 0, the root slope is the
    hub angle, which carries ``hub_inertia``).  A tip body adds ``payload_mass`` to
    the tip deflection DOF and ``payload_inertia`` to the tip slope DOF.
    """
    h = length / n_elements
    ke = ei / h ** 3 * np.array([[12, 6 * h, -12, 6 * h],
                                 [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                                 [-12, -6 * h, 12, -6 * h],
                                 [6 * h, 2 * h * h, -6 * h, 4 * h * h]])
    me = rho * h / 420.0 * np.array([[156, 22 * h, 54, -13 * h],
                                     [22 * h, 4 * h * h, 13 * h, -3 * h * h],
                                     [54, 13 * h, 156, -22 * h],
                                     [-13 * h, -3 * h * h, -22 * h, 4 * h * h]])
    nd = 2 * (n_elements + 1)
    K = np.zeros((nd, nd))
    M = np.zeros((nd, nd))
    for e in range(n_elements):
        s = slice(2 * e, 2 * e + 4)
        K[s, s] += ke
        M[s, s] += me
    M[nd - 2, nd - 2] += payload_mass
    M[nd - 1, nd - 1] += payload_inertia
    if root == "clamped":
        keep = np.arange(2, nd)
    elif root == "hub":
        M[1, 1] += hub_inertia
        keep = np.arange(1, nd)
    else:
        raise ValueError(root)
    w2 = scipy.linalg.eigh(K[np.ix_(keep, keep)], M[np.ix_(keep, keep)], eigvals_only=True)
    w2 = np.sort(w2)
    if root == "hub":
        w2 = w2[1:]                       # rigid rotation about the hub
    return np.sqrt(w2)


@pytest.fixture
def beam_fe() -> Callable[..., np.ndarray]:
    """The finite-element reference :func:`fe_beam_frequencies`."""
    return fe_beam_frequencies
