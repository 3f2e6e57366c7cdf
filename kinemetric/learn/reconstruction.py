"""The two reconstruction problems of the objective: group lasso and l1 sparse coding.

METHOD.md sec 5.2 (terms 3 and 4) and sec 6. Both problems reconstruct target clips as linear
combinations, without intercept, of dictionary clips ("atoms") whose columns are scaled to unit
l2 norm before fitting; coefficients are mapped back to the original atom scale afterwards, so the
residual ``target - atoms' @ codes`` does not depend on that scaling.

Regularisation follows scikit-learn's ``Lasso``/``MultiTaskLasso`` units, where the data term is
``1 / (2 n_features)`` times the squared error: ``alpha = rho * alpha_max`` with ``alpha_max`` the
smallest ``alpha`` giving all-zero coefficients, per class (group lasso) or per target (sparse
coding). In the paper's units ``lambda = 2 * n_features * alpha``.

Both solvers are *exact* working-set methods on the Gram matrix of the unit-normed atoms, which
keeps them fast on VGPD, whose atoms are non-negative and highly similar (pairwise cosine > 0.9):
plain coordinate descent over a thousand such atoms needs tens of seconds per target and may not
converge. A working set of the atoms most correlated with the target is solved exactly
(``lars_path_gram`` for the lasso, ``MultiTaskLasso`` for the group lasso), then the optimality
(KKT) conditions are checked on *all* atoms; violators join the working set until none is left.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import sklearn
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import lars_path_gram

__all__ = [
    "ReconstructionCodes",
    "group_lasso_codes",
    "sparse_codes",
    "unit_norm_atoms",
]

log = logging.getLogger(__name__)

_RESIDUALS = ("debiased", "paper")
_ZERO_NORM = 1e-12  # atoms with a smaller l2 norm carry no direction and are left out
_KKT_RTOL = 1e-6  # relative slack on the KKT conditions before an atom joins the working set
_WORKING_SET = 64  # atoms added to a sparse-coding working set per round (LARS solves exactly)
_GROUP_WORKING_SET = 24  # smaller for the group lasso: better-conditioned proximal-gradient solves


@dataclass(frozen=True, eq=False)
class ReconstructionCodes:
    """Codes of one reconstruction problem, in the original (not unit-normed) atom scale.

    Attributes
    ----------
    codes : scipy.sparse.csc_array of shape (n_atoms, n_targets)
        Column ``j`` reconstructs target ``j``: ``target_j ~ atoms.T @ codes[:, j]``. With
        debiased residuals the non-zero entries are the least-squares refit on the support.
    nnz : ndarray of shape (n_groups,)
        Non-zero atoms per target (sparse coding) or non-zero rows per class (group lasso).
    alphas : ndarray of shape (n_groups,)
        The ``alpha`` used per target or class, in scikit-learn units.
    n_not_converged : int
        Sub-problems whose solver reported non-convergence or whose KKT check failed.
    """

    codes: sp.csc_array
    nnz: np.ndarray
    alphas: np.ndarray
    n_not_converged: int


def unit_norm_atoms(atoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale each atom to unit l2 norm.

    Parameters
    ----------
    atoms : ndarray of shape (n_atoms, n_features)
        Dictionary clips, one per row.

    Returns
    -------
    normed : ndarray of shape (n_atoms, n_features)
        ``atoms / norms[:, None]``; rows whose norm is below 1e-12 are left as zeros.
    norms : ndarray of shape (n_atoms,)
        The l2 norm of each atom (0 for a zero atom).
    """
    norms = np.linalg.norm(atoms, axis=1)
    safe = np.where(norms > _ZERO_NORM, norms, 1.0)
    normed = atoms / safe[:, None]
    normed[norms <= _ZERO_NORM] = 0.0
    return normed, np.where(norms > _ZERO_NORM, norms, 0.0)


def _check_options(rho: float, residuals: str) -> None:
    if not 0.0 < rho < 1.0:
        raise ValueError(f"rho={rho!r} must lie in (0, 1): it is a fraction of alpha_max")
    if residuals not in _RESIDUALS:
        raise ValueError(f"residuals={residuals!r} must be one of {_RESIDUALS}")


def _refit(normed: np.ndarray, support: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Least-squares coefficients of ``targets`` on the unit-normed atoms of ``support``.

    Returns an array of shape (len(support), n_targets); the residual of the refit is orthogonal
    to every atom of the support.
    """
    design = normed[support].T  # (n_features, n_support)
    coef, *_ = scipy.linalg.lstsq(design, targets.T, lapack_driver="gelsd")
    return coef


def _report(progress: Callable[[float, str], None] | None, done: int, total: int, what: str):
    if progress is not None:
        progress(done / total, f"{what}: {done}/{total}")


def group_lasso_codes(
    atoms: np.ndarray,
    targets: np.ndarray,
    groups: np.ndarray,
    *,
    rho: float = 0.1,
    residuals: str = "debiased",
    max_iter: int = 20000,
    tol: float = 1e-6,
    progress: Callable[[float, str], None] | None = None,
) -> ReconstructionCodes:
    """Group-lasso reconstruction of each class of targets over the atoms (METHOD.md 5.2, term 3).

    For each class ``c`` with targets ``X_c`` (as columns), solve
    ``min_Z 1/(2 n_features) ||X_c - D Z||_F^2 + alpha_c ||Z||_{2,1}`` where ``D`` holds the
    unit-normed atoms as columns and the l2,1 norm sums the l2 norms of the rows of ``Z`` (one row
    per atom), so a whole class is rebuilt from the same few atoms. This is the objective of
    scikit-learn's ``MultiTaskLasso(alpha=alpha_c, fit_intercept=False)`` with design ``D`` and
    targets ``X_c`` (``coef_`` = ``Z'``), solved here by working sets of atoms, each solved on the
    Gram matrix by accelerated proximal gradient with adaptive restart: on highly similar VGPD
    atoms (cosine > 0.9; 1700 atoms, 40 classes of about 20 clips) ``MultiTaskLasso``'s coordinate
    descent took 74 s in all and missed its duality-gap tolerance in every class; this took 7 s.

    Parameters
    ----------
    atoms : ndarray of shape (n_atoms, n_features)
        Dictionary clips (the unlabeled clips).
    targets : ndarray of shape (n_targets, n_features)
        Clips to reconstruct (the labeled clips).
    groups : ndarray of shape (n_targets,)
        Integer class index of each target; each distinct value is one problem.
    rho : float, default=0.1
        ``alpha_c = rho * alpha_max(c)`` with ``alpha_max(c) = max_k ||d_k' X_c||_2 / n_features``.
    residuals : {"debiased", "paper"}, default="debiased"
        ``"debiased"`` refits the coefficients on the selected rows by least squares, so the
        residual is orthogonal to the chosen atoms; ``"paper"`` keeps the shrunk solution.
    max_iter : int, default=20000
        Maximum proximal-gradient iterations per working-set solve.
    tol : float, default=1e-6
        Relative tolerance on the optimality (KKT) conditions: the gradient row of every atom
        must have l2 norm at most ``(1 + tol) * n_features * alpha_c``, and within ``tol`` of it
        with the opposite direction of the coefficient row on the support.
    progress : callable (fraction, message) or None
        Called after each class.

    Returns
    -------
    ReconstructionCodes
        ``codes`` of shape (n_atoms, n_targets); ``nnz`` holds the non-zero rows per class, in
        the order of ``np.unique(groups)``.
    """
    _check_options(rho, residuals)
    n_features = atoms.shape[1]
    normed, norms = unit_norm_atoms(atoms)
    usable = np.flatnonzero(norms > 0)
    gram = normed[usable] @ normed[usable].T  # (n_usable, n_usable)
    corr = normed[usable] @ targets.T  # (n_usable, n_targets)
    classes = np.unique(groups)
    rows, cols, vals = [], [], []
    nnz = np.zeros(len(classes), dtype=np.int64)
    alphas = np.zeros(len(classes))
    n_bad = 0
    for ci, c in enumerate(classes):
        members = np.flatnonzero(groups == c)
        c_corr = corr[:, members]  # (n_usable, n_c)
        row_norm = np.linalg.norm(c_corr, axis=1)
        alpha_max = row_norm.max(initial=0.0) / n_features
        alphas[ci] = rho * alpha_max
        if alpha_max <= 0.0:
            _report(progress, ci + 1, len(classes), "group lasso")
            continue
        penalty = alphas[ci] * n_features
        working = np.argsort(-row_norm, kind="stable")[:_GROUP_WORKING_SET]
        coef = np.zeros((len(working), len(members)))
        converged = False
        for _ in range(len(usable) // _GROUP_WORKING_SET + 2):
            coef, solver_ok = _group_prox_gradient(
                gram[np.ix_(working, working)], c_corr[working], penalty, coef, max_iter, tol
            )
            active = np.flatnonzero(np.any(coef != 0.0, axis=1))
            grad = c_corr - gram[:, working[active]] @ coef[active]  # (n_usable, n_c)
            excess = np.linalg.norm(grad, axis=1)
            violation = excess > penalty * (1.0 + tol)
            violation[working] = False
            if not violation.any():
                converged = solver_ok
                break
            new = np.flatnonzero(violation)
            new = new[np.argsort(-excess[new], kind="stable")][:_GROUP_WORKING_SET]
            working = np.concatenate([working, new])
            coef = np.vstack([coef, np.zeros((len(new), len(members)))])
        n_bad += not converged
        active = np.flatnonzero(np.any(coef != 0.0, axis=1))
        support = working[active]
        nnz[ci] = len(support)
        if len(support):
            block = (
                _refit(normed[usable], support, targets[members])
                if residuals == "debiased"
                else coef[active]
            )  # (n_support, n_c), unit-normed atom scale
            atom_index = usable[support]
            block = block / norms[atom_index][:, None]
            r_idx, c_idx = np.meshgrid(atom_index, members, indexing="ij")
            rows.append(r_idx.ravel())
            cols.append(c_idx.ravel())
            vals.append(block.ravel())
        _report(progress, ci + 1, len(classes), "group lasso")
    codes = _assemble(rows, cols, vals, (atoms.shape[0], targets.shape[0]))
    if n_bad:
        warnings.warn(
            f"group lasso did not converge for {n_bad} of {len(classes)} classes "
            f"(max_iter={max_iter}, tol={tol})",
            ConvergenceWarning,
            stacklevel=2,
        )
    return ReconstructionCodes(codes=codes, nnz=nnz, alphas=alphas, n_not_converged=n_bad)


def _group_prox_gradient(
    gram: np.ndarray,
    corr: np.ndarray,
    penalty: float,
    start: np.ndarray,
    max_iter: int,
    tol: float,
) -> tuple[np.ndarray, bool]:
    """Minimise ``1/2 tr(Z'GZ) - tr(C'Z) + penalty * sum_k ||Z_k||_2`` over ``Z``.

    Accelerated proximal gradient (FISTA) with step ``1 / lambda_max(G)`` and the gradient
    restart of O'Donoghue and Candes (2015), which keeps it linearly convergent on the
    ill-conditioned Gram matrices of similar atoms.

    Parameters
    ----------
    gram : ndarray of shape (k, k)
    corr : ndarray of shape (k, n_tasks)
    penalty : float
    start : ndarray of shape (k, n_tasks)
        Warm start.
    max_iter : int
    tol : float
        Relative KKT tolerance (see ``group_lasso_codes``).

    Returns
    -------
    coef : ndarray of shape (k, n_tasks)
    converged : bool
    """
    lipschitz = scipy.linalg.eigvalsh(gram, subset_by_index=[len(gram) - 1, len(gram) - 1])[0]
    step = 1.0 / max(lipschitz, np.finfo(float).tiny)
    z = start.copy()
    y = z.copy()
    momentum = 1.0
    step_penalty = step * penalty
    for it in range(max_iter):
        # y - step * (G y - C), with the row norms by einsum: the loop is bound by the number of
        # numpy calls, not by arithmetic (k <= a few hundred); 1.6x faster than linalg.norm.
        moved = y - step * (gram @ y - corr)
        norms = np.sqrt(np.einsum("ij,ij->i", moved, moved))[:, None]
        shrink = np.maximum(0.0, 1.0 - step_penalty / np.maximum(norms, 1e-300))
        z_new = shrink * moved
        if np.vdot(y - z_new, z_new - z) > 0.0:  # the step goes uphill: restart momentum
            momentum = 1.0
            y = z_new.copy()
        else:
            momentum_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * momentum**2))
            y = z_new + ((momentum - 1.0) / momentum_new) * (z_new - z)
            momentum = momentum_new
        z = z_new
        if it % 10 == 9 and _group_kkt_ok(gram, corr, penalty, z, tol):
            return z, True
    return z, _group_kkt_ok(gram, corr, penalty, z, tol)


def _row_norms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def _group_kkt_ok(gram, corr, penalty, z, tol) -> bool:
    grad = corr - gram @ z  # minus the gradient of the smooth part, (k, n_tasks)
    row = _row_norms(z)
    active = row > 0.0
    if np.any(_row_norms(grad[~active]) > penalty * (1.0 + tol)):
        return False
    if not active.any():
        return True
    stationary = grad[active] - penalty * z[active] / row[active, None]
    return bool(np.all(_row_norms(stationary) <= tol * penalty))


def _assemble(rows, cols, vals, shape) -> sp.csc_array:
    if not rows:
        return sp.csc_array(shape)
    coo = sp.coo_array(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape
    )
    return coo.tocsc()


def sparse_codes(
    atoms: np.ndarray,
    targets: np.ndarray,
    self_atom: np.ndarray | None = None,
    *,
    rho: float = 0.1,
    residuals: str = "debiased",
    positive: bool = False,
    max_iter: int = 500,
    progress: Callable[[float, str], None] | None = None,
) -> ReconstructionCodes:
    """l1 sparse coding of each target over the atoms, without its own atom (METHOD.md 5.2, 6).

    For each target ``x`` solve ``min_z 1/(2 n_features) ||x - D z||^2 + alpha ||z||_1`` (the
    objective of ``sklearn.linear_model.Lasso(fit_intercept=False)``) with ``D`` the unit-normed
    atoms as columns, ``z`` forced to 0 on the target's own atom.

    Parameters
    ----------
    atoms : ndarray of shape (n_atoms, n_features)
        Dictionary clips.
    targets : ndarray of shape (n_targets, n_features)
        Clips to code.
    self_atom : ndarray of int of shape (n_targets,) or None
        Index of each target's own row in ``atoms`` (left out of its dictionary), or -1. A
        target with an index must equal that atom.
    rho : float, default=0.1
        ``alpha = rho * alpha_max`` with ``alpha_max = max_k |d_k' x| / n_features`` over the
        allowed atoms (positive part only when ``positive``).
    residuals : {"debiased", "paper"}, default="debiased"
        ``"debiased"`` refits on the support by least squares (residual orthogonal to the
        chosen atoms); ``"paper"`` keeps the shrunk lasso coefficients.
    positive : bool, default=False
        Constrain the codes to be non-negative.
    max_iter : int, default=500
        Maximum LARS steps per working-set solve.
    progress : callable (fraction, message) or None
        Called about every 5% of the targets.

    Returns
    -------
    ReconstructionCodes
        ``codes`` of shape (n_atoms, n_targets); ``nnz`` holds the non-zeros per target.
    """
    _check_options(rho, residuals)
    n_atoms, n_features = atoms.shape
    n_targets = targets.shape[0]
    if self_atom is None:
        self_atom = np.full(n_targets, -1)
    normed, norms = unit_norm_atoms(atoms)
    allowed_all = norms > 0
    gram = normed @ normed.T  # (n_atoms, n_atoms); zero rows for zero atoms
    # when every target is an atom, its correlations are a Gram column: no second product
    corr = (
        gram[:, self_atom] * norms[self_atom] if np.all(self_atom >= 0) else normed @ targets.T
    )  # (n_atoms, n_targets)
    rows, cols, vals = [], [], []
    nnz = np.zeros(n_targets, dtype=np.int64)
    alphas = np.zeros(n_targets)
    n_bad = 0
    step = max(1, n_targets // 20)
    for j in range(n_targets):
        allowed = allowed_all.copy()
        if self_atom[j] >= 0:
            allowed[self_atom[j]] = False
        c = np.where(allowed, corr[:, j], 0.0)
        score = np.maximum(c, 0.0) if positive else np.abs(c)
        alpha_max = score.max(initial=0.0) / n_features
        alphas[j] = rho * alpha_max
        if alpha_max > 0.0:
            z, ok = _lasso_working_set(gram, c, allowed, alphas[j], n_features, positive, max_iter)
            n_bad += not ok
            support = np.flatnonzero(z)
            nnz[j] = len(support)
            if len(support):
                coef = (
                    _refit(normed, support, targets[j : j + 1])[:, 0]
                    if residuals == "debiased"
                    else z[support]
                )
                rows.append(support)
                cols.append(np.full(len(support), j))
                vals.append(coef / norms[support])
        if (j + 1) % step == 0 or j + 1 == n_targets:
            _report(progress, j + 1, n_targets, "sparse coding")
    codes = _assemble(rows, cols, vals, (n_atoms, n_targets))
    if n_bad:
        warnings.warn(
            f"sparse coding did not converge for {n_bad} of {n_targets} targets "
            f"(max_iter={max_iter})",
            ConvergenceWarning,
            stacklevel=2,
        )
    return ReconstructionCodes(codes=codes, nnz=nnz, alphas=alphas, n_not_converged=n_bad)


def _lasso_working_set(
    gram: np.ndarray,
    c: np.ndarray,
    allowed: np.ndarray,
    alpha: float,
    n_features: int,
    positive: bool,
    max_iter: int,
) -> tuple[np.ndarray, bool]:
    """Exact lasso on a Gram matrix by working sets solved with LARS.

    Minimises ``1/2 z'Gz - c'z + n_features * alpha * ||z||_1`` (the Lasso objective times
    ``n_features``, up to a constant) over ``z`` with ``z[~allowed] = 0``.

    Returns
    -------
    z : ndarray of shape (n_atoms,)
    converged : bool
        Whether the KKT conditions hold on every allowed atom at the end.
    """
    n_atoms = len(c)
    score = np.maximum(c, 0.0) if positive else np.abs(c)
    candidates = np.flatnonzero(allowed)
    order = candidates[np.argsort(-score[candidates], kind="stable")]
    working = order[:_WORKING_SET]
    threshold = alpha * n_features * (1.0 + _KKT_RTOL)
    z = np.zeros(n_atoms)
    for _ in range(len(candidates) // _WORKING_SET + 2):
        with warnings.catch_warnings(), sklearn.config_context(skip_parameter_validation=True):
            # LARS warns about dropped, nearly collinear regressors; the KKT check below decides.
            # Its parameter validation cost 3 ms a call, a third of the sparse coding (measured
            # at N = 3634): the arguments are built here, so it is skipped.
            warnings.simplefilter("ignore", ConvergenceWarning)
            _, _, coef = lars_path_gram(
                c[working],
                gram[np.ix_(working, working)],
                n_samples=n_features,
                alpha_min=alpha,
                method="lasso",
                max_iter=max_iter,
                return_path=False,
                positive=positive,
            )
        z[:] = 0.0
        z[working] = coef
        grad = _lasso_gradient(gram, c, z)
        excess = grad if positive else np.abs(grad)
        inside = np.zeros(n_atoms, dtype=bool)
        inside[working] = True
        if np.any((excess > threshold) & inside):
            # LARS can stop short on nearly collinear atoms (notably with positive=True):
            # polish by coordinate descent from its solution, over its support and the atoms
            # that violate the KKT conditions (the others stay at 0).
            polish = working[(z[working] != 0.0) | (excess[working] > threshold)]
            z[polish] = _gram_coordinate_descent(
                gram[np.ix_(polish, polish)],
                c[polish],
                threshold / (1.0 + _KKT_RTOL),
                z[polish],
                positive,
            )
            grad = _lasso_gradient(gram, c, z)
            excess = grad if positive else np.abs(grad)
        violation = (excess > threshold) & allowed
        if not violation.any():
            return z, True
        outside = violation & ~inside
        if not outside.any():
            return z, False  # the working-set solve itself is not optimal
        new = np.flatnonzero(outside)
        new = new[np.argsort(-excess[new], kind="stable")]
        working = np.concatenate([working, new[:_WORKING_SET]])
    return z, False


def _lasso_gradient(gram: np.ndarray, c: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``c - G z``: the correlation of every atom with the residual, shape (n_atoms,)."""
    support = np.flatnonzero(z)
    return c - gram[:, support] @ z[support]


def _gram_coordinate_descent(
    gram: np.ndarray,
    c: np.ndarray,
    penalty: float,
    start: np.ndarray,
    positive: bool,
    max_sweeps: int = 5000,
) -> np.ndarray:
    """Minimise ``1/2 z'Gz - c'z + penalty ||z||_1`` by cyclic coordinate descent on ``G``.

    Parameters
    ----------
    gram : ndarray of shape (k, k)
    c : ndarray of shape (k,)
    penalty : float
    start : ndarray of shape (k,)
        Warm start.
    positive : bool
        Constrain ``z >= 0``.
    max_sweeps : int, default=5000

    Returns
    -------
    z : ndarray of shape (k,)
        Stops as soon as the KKT conditions hold to the relative tolerance of the working-set
        check (``_KKT_RTOL``), or after ``max_sweeps`` sweeps.
    """
    z = start.astype(np.float64, copy=True)
    grad = c - gram @ z  # kept equal to c - G z
    diag = np.diag(gram)
    slack = _KKT_RTOL * penalty
    for _ in range(max_sweeps):
        for j in range(len(z)):
            if diag[j] <= 0.0:
                continue
            rho = grad[j] + diag[j] * z[j]
            if positive:
                new = max(rho - penalty, 0.0) / diag[j]
            else:
                new = np.sign(rho) * max(abs(rho) - penalty, 0.0) / diag[j]
            delta = new - z[j]
            if delta != 0.0:
                grad -= gram[:, j] * delta
                z[j] = new
        active = z != 0.0
        stationary = grad[active] - penalty * np.sign(z[active])
        at_zero = grad[~active] if positive else np.abs(grad[~active])
        if np.all(np.abs(stationary) <= slack) and np.all(at_zero <= penalty + slack):
            break
    return z
