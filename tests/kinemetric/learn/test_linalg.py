from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from kinemetric.learn import _linalg


def test_robust_eigh_matches_scipy_when_the_subset_call_works():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(12, 12))
    A = A + A.T
    want = scipy.linalg.eigh(A, subset_by_index=[8, 11])
    got = _linalg.eigh(A, subset_by_index=[8, 11])
    np.testing.assert_allclose(got[0], want[0])
    np.testing.assert_allclose(np.abs(got[1]), np.abs(want[1]), atol=1e-10)


def test_robust_eigh_falls_back_to_a_full_decomposition(monkeypatch):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(10, 10))
    A = A + A.T
    full_vals, full_vecs = np.linalg.eigh(A)
    real = scipy.linalg.eigh

    def flaky(a, b=None, **kwargs):
        if kwargs.get("subset_by_index") is not None:
            raise np.linalg.LinAlgError("Internal Error.")
        return real(a, b, **kwargs)

    monkeypatch.setattr(scipy.linalg, "eigh", flaky)
    vals, vecs = _linalg.eigh(A, subset_by_index=[7, 9], driver="evr")
    np.testing.assert_allclose(vals, full_vals[7:])
    np.testing.assert_allclose(np.abs(vecs), np.abs(full_vecs[:, 7:]), atol=1e-10)
    only = _linalg.eigh(A, eigvals_only=True, subset_by_index=[0, 1])
    np.testing.assert_allclose(only, full_vals[:2])
    with pytest.raises(np.linalg.LinAlgError):
        _linalg.eigh(A, np.eye(10), subset_by_index=[0, 1])  # no fallback for (A, B)
