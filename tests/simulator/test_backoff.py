"""The one retry policy: doubling delays up to a ceiling, back to the first after a success."""

from __future__ import annotations

import pytest

from simulator.backoff import Backoff


def test_delays_double_up_to_the_ceiling_and_reset() -> None:
    backoff = Backoff(0.1, 0.5)
    assert [backoff.next_delay() for _ in range(5)] == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    backoff.reset()
    assert backoff.next_delay() == pytest.approx(0.1)


def test_a_factor_of_one_is_a_constant_delay() -> None:
    backoff = Backoff(0.3, 0.3, factor=1.0)
    assert {backoff.next_delay() for _ in range(3)} == {0.3}


@pytest.mark.parametrize(
    ("initial", "ceiling", "factor"), [(0.0, 1.0, 2.0), (1.0, 0.5, 2.0), (0.1, 1.0, 0.5)]
)
def test_nonsense_settings_are_refused(initial: float, ceiling: float, factor: float) -> None:
    with pytest.raises(ValueError, match="backoff needs"):
        Backoff(initial, ceiling, factor)
