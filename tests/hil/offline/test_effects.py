"""hil/offline/effects.py: what a real-time loop suffers, drawn for the offline simulators."""
import numpy as np
import pytest

from controller.errors import ConfigError
from hil.offline.effects import LoopEffectsConfig, draws, split


def test_stale_and_late_periods_are_drawn_independently_at_their_own_rates():
    stale, late = draws(LoopEffectsConfig(stale_probability=0.1, late_probability=0.4, seed=5), 20000)
    assert stale.mean() == pytest.approx(0.1, abs=0.01) and late.mean() == pytest.approx(0.4, abs=0.015)
    # independent: P(both) = P(stale) P(late), not one column used for both
    assert (stale & late).mean() == pytest.approx(0.04, abs=0.006)
    assert not np.array_equal(stale, late[: len(stale)])


def test_the_same_seed_draws_the_same_periods_and_another_seed_others():
    a = draws(LoopEffectsConfig(stale_probability=0.2, late_probability=0.2, seed=1), 1000)
    b = draws(LoopEffectsConfig(stale_probability=0.2, late_probability=0.2, seed=1), 1000)
    c = draws(LoopEffectsConfig(stale_probability=0.2, late_probability=0.2, seed=2), 1000)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_a_late_command_arrives_after_its_fraction_of_the_period():
    # the first part is the one the previous command still drives: late_fraction x dt
    first, second = split(LoopEffectsConfig(late_probability=0.1, late_fraction=0.3), 1e-3)
    assert first == pytest.approx(0.3e-3) and second == pytest.approx(0.7e-3)


@pytest.mark.parametrize("field,value", [("stale_probability", 1.5), ("late_probability", -0.1),
                                         ("late_fraction", 0.0), ("late_fraction", 1.0)])
def test_settings_out_of_range_are_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        LoopEffectsConfig(**{field: value})
