import numpy as np
import pytest
from sklearn.decomposition import sparse_encode
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import Lasso, MultiTaskLasso

from kinemetric.learn.reconstruction import group_lasso_codes, sparse_codes, unit_norm_atoms

from .helpers import vgpd_like


@pytest.fixture
def gaussian():
    """Well-conditioned random atoms, where the reference solvers converge tightly."""
    rng = np.random.default_rng(3)
    atoms = rng.normal(size=(30, 80))
    groups = np.repeat([0, 1, 2], 4)
    targets = rng.normal(size=(12, 3)) @ atoms[:3] + 0.3 * rng.normal(size=(12, 80))
    return atoms, targets, groups


@pytest.fixture
def atoms_targets():
    X, classes = vgpd_like(n_clips=60, n_features=50, seed=1)
    return X[:40], X[40:], classes[40:]


def test_lasso_and_sparse_encode_scalings_agree(gaussian):
    atoms, targets, _ = gaussian
    normed, _ = unit_norm_atoms(atoms)
    d = atoms.shape[1]
    x = targets[0]
    lam = 0.1 * np.abs(normed @ x).max() * 2  # paper units: lambda = 2 d alpha
    lasso = Lasso(alpha=lam / (2 * d), fit_intercept=False, max_iter=100_000, tol=1e-14)
    lasso.fit(normed.T, x)
    for algorithm in ("lasso_cd", "lasso_lars"):
        code = sparse_encode(x[None], normed, algorithm=algorithm, alpha=lam / 2, max_iter=100_000)[
            0
        ]
        np.testing.assert_allclose(lasso.coef_, code, atol=1e-6)
    assert np.count_nonzero(lasso.coef_) > 0


def test_alpha_max_gives_all_zero_coefficients(atoms_targets):
    atoms, targets, groups = atoms_targets
    normed, _ = unit_norm_atoms(atoms)
    d = atoms.shape[1]
    x = targets[0]
    alpha_max = np.abs(normed @ x).max() / d
    assert not np.any(Lasso(alpha=alpha_max, fit_intercept=False).fit(normed.T, x).coef_)
    below = Lasso(alpha=0.9 * alpha_max, fit_intercept=False, tol=1e-12, max_iter=100_000)
    assert np.any(below.fit(normed.T, x).coef_)
    X_c = targets[groups == groups[0]]
    alpha_g = np.linalg.norm(normed @ X_c.T, axis=1).max() / d
    mtl = MultiTaskLasso(alpha=alpha_g, fit_intercept=False).fit(normed.T, X_c.T)
    assert mtl.coef_.shape == (X_c.shape[0], atoms.shape[0])  # (n_c, N_U) = Z_c'
    assert not np.any(mtl.coef_)


def _lasso_objective(atoms, x, z, alpha):
    return 0.5 / x.size * np.sum((x - atoms.T @ z) ** 2) + alpha * np.abs(z).sum()


def test_sparse_codes_match_lasso_without_the_self_atom(atoms_targets):
    atoms, _, _ = atoms_targets
    result = sparse_codes(atoms, atoms, np.arange(len(atoms)), rho=0.1, residuals="paper")
    codes = result.codes.toarray()
    assert np.all(np.diag(codes) == 0)
    normed, norms = unit_norm_atoms(atoms)
    d = atoms.shape[1]
    for i in (0, 7, 23):
        keep = np.arange(len(atoms)) != i
        alpha = 0.1 * np.abs(normed[keep] @ atoms[i]).max() / d
        assert result.alphas[i] == pytest.approx(alpha, rel=1e-12)
        ref = Lasso(alpha=alpha, fit_intercept=False, max_iter=200_000, tol=1e-14)
        ref.fit(normed[keep].T, atoms[i])
        ours = (codes[:, i] * norms)[keep]  # back to unit-normed atom units
        obj_ours = _lasso_objective(normed[keep], atoms[i], ours, alpha)
        obj_ref = _lasso_objective(normed[keep], atoms[i], ref.coef_, alpha)
        assert obj_ours <= obj_ref + 1e-9 * obj_ref
        np.testing.assert_allclose(ours, ref.coef_, atol=1e-5 * np.abs(ref.coef_).max())
    assert result.nnz.mean() > 0


def test_debiased_sparse_residual_is_orthogonal_to_the_chosen_atoms(atoms_targets):
    atoms, targets, _ = atoms_targets
    result = sparse_codes(atoms, targets, None, rho=0.1, residuals="debiased")
    codes = result.codes.toarray()
    for j in range(len(targets)):
        support = np.flatnonzero(codes[:, j])
        assert support.size > 0
        residual = targets[j] - atoms.T @ codes[:, j]
        assert np.abs(atoms[support] @ residual).max() < 1e-8 * np.linalg.norm(targets[j]) ** 2


def test_positive_codes_are_non_negative_and_optimal(atoms_targets):
    atoms, targets, _ = atoms_targets
    result = sparse_codes(atoms, targets, None, rho=0.05, residuals="paper", positive=True)
    assert result.n_not_converged == 0
    assert result.codes.nnz > 0
    assert result.codes.data.min() >= 0.0
    normed, norms = unit_norm_atoms(atoms)
    codes = result.codes.toarray() * norms[:, None]
    for j in range(len(targets)):
        ref = Lasso(
            alpha=result.alphas[j], fit_intercept=False, positive=True, tol=1e-14, max_iter=200_000
        ).fit(normed.T, targets[j])
        obj = _lasso_objective(normed, targets[j], codes[:, j], result.alphas[j])
        assert obj <= _lasso_objective(normed, targets[j], ref.coef_, result.alphas[j]) + 1e-9 * obj


@pytest.mark.parametrize("data", ["gaussian", "atoms_targets"])
def test_group_lasso_matches_multitask_lasso(data, request):
    atoms, targets, groups = request.getfixturevalue(data)
    result = group_lasso_codes(atoms, targets, groups, rho=0.1, residuals="paper")
    codes = result.codes.toarray()  # (n_atoms, n_targets)
    normed, norms = unit_norm_atoms(atoms)
    d = atoms.shape[1]
    for ci, c in enumerate(np.unique(groups)):
        members = groups == c
        X_c = targets[members]
        alpha = 0.1 * np.linalg.norm(normed @ X_c.T, axis=1).max() / d
        assert result.alphas[ci] == pytest.approx(alpha, rel=1e-12)
        ref = MultiTaskLasso(alpha=alpha, fit_intercept=False, max_iter=100_000, tol=1e-12)
        ref.fit(normed.T, X_c.T)
        ours = (codes[:, members] * norms[:, None]).T  # (n_c, n_atoms), like coef_

        def objective(coef, X_c=X_c, alpha=alpha):
            return 0.5 / d * np.sum((X_c.T - normed.T @ coef.T) ** 2) + alpha * np.sum(
                np.linalg.norm(coef, axis=0)
            )

        assert objective(ours) <= objective(ref.coef_) * (1 + 1e-8)
        if data == "gaussian":  # well conditioned: the minimiser itself is pinned down
            np.testing.assert_allclose(ours, ref.coef_, atol=1e-6 * np.abs(ref.coef_).max())
            rows = np.flatnonzero(np.any(ref.coef_ != 0, axis=0))
            assert result.nnz[ci] == rows.size


def test_debiased_group_residual_is_orthogonal_to_the_chosen_atoms(atoms_targets):
    atoms, targets, groups = atoms_targets
    result = group_lasso_codes(atoms, targets, groups, rho=0.1)
    codes = result.codes.toarray()
    for c in np.unique(groups):
        members = np.flatnonzero(groups == c)
        rows = np.flatnonzero(np.any(codes[:, members] != 0, axis=1))
        assert rows.size > 0
        residual = targets[members] - codes[:, members].T @ atoms  # (n_c, n_features)
        assert np.abs(atoms[rows] @ residual.T).max() < 1e-8 * np.sum(targets[members] ** 2)


def test_zero_atoms_are_left_out(atoms_targets):
    atoms, targets, groups = atoms_targets
    atoms = atoms.copy()
    atoms[3] = 0.0
    sc = sparse_codes(atoms, targets, None)
    gl = group_lasso_codes(atoms, targets, groups)
    assert sc.codes.toarray()[3].sum() == 0 and gl.codes.toarray()[3].sum() == 0
    assert np.all(np.isfinite(sc.codes.data)) and np.all(np.isfinite(gl.codes.data))


def test_non_convergence_warns(atoms_targets):
    atoms, targets, groups = atoms_targets
    with pytest.warns(ConvergenceWarning, match="group lasso did not converge"):
        group_lasso_codes(atoms, targets, groups, rho=0.01, max_iter=1)


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"rho": 0.0}, "rho=0.0"), ({"residuals": "x"}, "residuals='x'")]
)
def test_bad_options_are_named(atoms_targets, kwargs, match):
    atoms, targets, groups = atoms_targets
    with pytest.raises(ValueError, match=match):
        sparse_codes(atoms, targets, None, **kwargs)
