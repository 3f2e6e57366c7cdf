import itertools
import warnings

import numpy as np
import pytest

from kinemetric.learn.trace_ratio import add_ridge, reduce_to_span, trace_ratio


def _problem(r=40, rank_a=12, seed=0):
    rng = np.random.default_rng(seed)
    Fa = rng.normal(size=(r, rank_a))
    Fb = rng.normal(size=(r, 3 * r))
    A = Fa @ Fa.T
    B, _ = add_ridge(Fb @ Fb.T / (3 * r), 1e-2)
    return A, B


def _f(A, B, lam, k):
    return np.sort(np.linalg.eigvalsh(A - lam * B))[::-1][:k].sum()


def test_laplacian_form_equals_the_pair_sum():
    rng = np.random.default_rng(0)
    X_L = rng.normal(size=(7, 15))  # (d, N_L): columns are clips, as in METHOD.md
    labels = rng.integers(0, 3, 15)
    K = (labels[:, None] == labels[None, :]).astype(float)
    np.fill_diagonal(K, 0.0)
    L = np.diag(K.sum(axis=1)) - K
    explicit = np.zeros((7, 7))
    for i, j in itertools.combinations(range(15), 2):
        if K[i, j]:
            diff = X_L[:, i] - X_L[:, j]
            explicit += np.outer(diff, diff)
    assert np.abs(X_L @ L @ X_L.T - explicit).max() < 1e-10
    # and the closed forms used by the estimator
    closed = np.zeros((7, 7))
    for c in np.unique(labels):
        Xc = X_L[:, labels == c]
        centred = Xc - Xc.mean(axis=1, keepdims=True)
        closed += Xc.shape[1] * centred @ centred.T
    assert np.abs(closed - explicit).max() < 1e-10
    K_d = (labels[:, None] != labels[None, :]).astype(float)
    L_d = np.diag(K_d.sum(axis=1)) - K_d
    centred = X_L - X_L.mean(axis=1, keepdims=True)
    assert np.abs(15 * centred @ centred.T - closed - X_L @ L_d @ X_L.T).max() < 1e-10


@pytest.mark.parametrize(("seed", "k"), [(0, 8), (1, 8), (2, 30)])  # k > r/2: complement path
def test_newton_is_monotone_and_finds_the_root(seed, k):
    A, B = _problem(seed=seed)
    res = trace_ratio(A, B, k)
    assert res.method == "newton" and res.converged
    assert 2 <= res.n_iter <= 30
    steps = np.diff(res.lambdas[1:])
    assert np.all(steps >= -1e-12 * np.abs(res.lambdas[2:]))
    W = res.components
    np.testing.assert_allclose(W.T @ W, np.eye(k), atol=1e-12)
    assert abs(_f(A, B, res.ratio, k)) <= 1e-8 * np.trace(W.T @ A @ W)
    assert res.ratio == pytest.approx(np.trace(W.T @ A @ W) / np.trace(W.T @ B @ W), rel=1e-14)
    # W is optimal: random orthonormal W and the ratio-trace W do no better
    rng = np.random.default_rng(seed)
    for _ in range(20):
        Q, _ = np.linalg.qr(rng.normal(size=(A.shape[0], k)))
        assert np.trace(Q.T @ A @ Q) / np.trace(Q.T @ B @ Q) <= res.ratio


def test_result_does_not_depend_on_the_start():
    A, B = _problem(seed=4)
    zero = trace_ratio(A, B, 6, init="zero")
    ratio_trace = trace_ratio(A, B, 6, init="ratio_trace")
    assert abs(zero.ratio - ratio_trace.ratio) <= 1e-8 * zero.ratio
    P0 = zero.components @ zero.components.T
    P1 = ratio_trace.components @ ratio_trace.components.T
    assert np.abs(P0 - P1).max() < 1e-8


def test_bisection_fallback_when_newton_runs_out_of_steps():
    A, B = _problem(seed=5)
    newton = trace_ratio(A, B, 8)
    assert newton.n_iter > 2
    fallback = trace_ratio(A, B, 8, max_iter=2)  # two Newton steps cannot meet the stopping rule
    assert fallback.method == "bisection" and fallback.converged
    assert fallback.n_iter > 2
    assert abs(fallback.ratio - newton.ratio) <= 1e-8 * newton.ratio
    assert abs(_f(A, B, fallback.ratio, 8)) <= 1e-8 * np.trace(A)


def test_degenerate_eigenspace_gets_a_deterministic_basis():
    # A lives on the first 3 coordinates, B is the identity: 5 of the d' = 8 directions come from
    # a 7-dimensional tied eigenspace (eigenvalue -rho*), which is split by B_unreg, then the data.
    rng = np.random.default_rng(0)
    r, k = 10, 8
    A = np.zeros((r, r))
    F = rng.normal(size=(3, 3))
    A[:3, :3] = F @ F.T
    B_unreg = np.zeros((r, r))
    B_unreg[3, 3] = 5.0  # the worst tied direction by the B form
    B, _ = add_ridge(B_unreg, 1.0)
    U = np.linalg.qr(rng.normal(size=(50, r)))[0]
    data = U * np.arange(1, r + 1)  # uncorrelated coordinates, variance growing with the index
    results = []
    for _ in range(3):
        Q = np.eye(r)  # rotate the tied coordinates 4..9, solve, rotate back
        Q[4:, 4:] = np.linalg.qr(rng.normal(size=(r - 4, r - 4)))[0]
        res = trace_ratio(Q.T @ A @ Q, Q.T @ B @ Q, k, B_unreg=Q.T @ B_unreg @ Q, data=data @ Q)
        W = Q @ res.components
        idx = np.argmax(np.abs(W), axis=0)
        results.append(W * np.sign(W[idx, np.arange(k)]))  # signs are fixed in the solved frame
    for W in results[1:]:
        np.testing.assert_allclose(W, results[0], atol=1e-9)
    tail = results[0][:, 3:]  # the 5 directions chosen inside the tied space
    assert np.abs(tail[3]).max() < 1e-9  # the coordinate with a positive B form is left out
    assert np.abs(tail[:3]).max() < 1e-9
    chosen = np.argmax(np.abs(tail), axis=0)
    np.testing.assert_array_equal(chosen, [9, 8, 7, 6, 5])  # by descending data variance


def test_nullspace_first_takes_the_top_of_a_inside_null_b():
    rng = np.random.default_rng(1)
    r, k = 12, 3
    F = rng.normal(size=(r, r))
    A = F @ F.T
    B_unreg = np.diag([1.0] * 6 + [0.0] * 6)
    B, _ = add_ridge(B_unreg, 1e-2)
    res = trace_ratio(A, B, k, B_unreg=B_unreg, nullspace_first=True)
    assert res.method == "nullspace" and res.ratio == np.inf
    W = res.components
    assert np.abs(W[:6]).max() < 1e-12
    expected = np.linalg.eigvalsh(A[6:, 6:])[::-1][:k].sum()
    assert np.trace(W.T @ A @ W) == pytest.approx(expected, rel=1e-12)
    # with a null space smaller than d' the usual solver runs
    assert trace_ratio(A, B, 7, B_unreg=B_unreg, nullspace_first=True).method == "newton"


def test_invalid_problems_raise_named_errors():
    A, B = _problem(r=10)
    with pytest.raises(ValueError, match="n_components=10 must satisfy"):
        trace_ratio(A, B, 10)
    with pytest.raises(ValueError, match="positive definite"):
        trace_ratio(A, np.zeros_like(B), 3)
    with pytest.raises(ValueError, match="init='x'"):
        trace_ratio(A, B, 3, init="x")


def test_non_monotone_steps_are_not_reported_on_a_sane_problem():
    A, B = _problem(seed=7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trace_ratio(A, B, 5)


def test_reduce_to_span_keeps_the_uncentred_span():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, 3)) @ rng.normal(size=(3, 20)) + 5.0  # rank 4 with the offset
    P, s = reduce_to_span(X)
    assert P.shape == (20, 4)
    np.testing.assert_allclose(P.T @ P, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(X @ P @ P.T, X, atol=1e-10)
