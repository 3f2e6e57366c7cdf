"""scikit-learn's estimator checks over the registry of learners.

The block-selecting baselines are checked with blocks that fit the checks' small inputs (a few
features instead of 1683), and NCA with fewer iterations. Every check passes, so no check is
declared through sklearn's ``expected_failed_checks``; ``xfail_strict`` would turn a newly
passing expected failure into an error if one were ever added.
"""

from typing import Any

from sklearn.utils.estimator_checks import parametrize_with_checks

from kinemetric.learn import LEARNERS, make_learner

SMALL: dict[str, dict[str, Any]] = {
    "b1_relational": {"blocks": ((0, 1), (1, 2))},
    "vjrd_afs": {"block": (0, 2)},
    "nca": {"max_iter": 10},
}

ESTIMATORS = [make_learner(name, **SMALL.get(name, {})) for name in LEARNERS]


@parametrize_with_checks(ESTIMATORS, xfail_strict=True)
def test_sklearn_compatible(estimator, check):
    check(estimator)


def test_every_registered_learner_is_checked():
    assert [type(e) for e in ESTIMATORS] == [cls for cls, _ in LEARNERS.values()]
