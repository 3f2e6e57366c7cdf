from __future__ import annotations

import numpy as np
import pytest

from kinemetric.evaluate.snapshot import LONG_TAKE_FACTOR, long_unlabeled


def test_only_unlabeled_clips_beyond_the_factor_of_the_longest_labeled_are_left_out():
    durations = [3.0, 8.0, 20.0, 20.1, 300.0, 400.0]
    y = ["a", "b", "-1", "-1", "-1", "c"]  # a labeled 400 s clip would raise the bar: not here
    out = long_unlabeled(durations[:5], y[:5])
    assert out.longest_labeled_s == 8.0 and out.threshold_s == LONG_TAKE_FACTOR * 8.0 == 20.0
    assert out.mask.tolist() == [False, False, False, True, True] and out.n_left_out == 2
    assert long_unlabeled(durations, y).n_left_out == 0  # the labeled take sets the bar


def test_integer_labels_unknown_durations_and_no_labels():
    out = long_unlabeled([1.0, np.nan, 50.0], [0, -1, -1])
    assert out.mask.tolist() == [False, False, True]  # an unknown duration never qualifies
    none = long_unlabeled([1.0, 50.0], [-1, -1])
    assert none.threshold_s is None and not none.mask.any()


@pytest.mark.parametrize("factor", [0.5, np.inf, np.nan])
def test_a_bad_factor_is_refused_naming_it(factor):
    with pytest.raises(ValueError, match="factor="):
        long_unlabeled([1.0], [0], factor=factor)


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="durations_s has shape"):
        long_unlabeled([1.0, 2.0], [0])
