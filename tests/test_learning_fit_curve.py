"""benchmarks.learning_fit_curve: the per-row accuracy a closure share asks of a model that never recovers."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.learning_fit_curve import accuracy_for_exact


def test_one_length_needs_the_root_of_the_share() -> None:
    assert accuracy_for_exact(np.array([400]), 0.25) == pytest.approx(0.25 ** (1 / 400), abs=1e-9)


def test_mixed_lengths_meet_the_share_and_ask_less_than_their_mean_length() -> None:
    rows = np.array([100, 700])
    a = accuracy_for_exact(rows, 0.25)
    assert np.mean(a**rows) == pytest.approx(0.25, abs=1e-9)
    # the short sequence carries the share: a uniform length of 400 would ask more
    assert a < accuracy_for_exact(np.array([400]), 0.25)
