"""The swing-time cost λ·Σ|T_sw − T_sw,r| on hand-worked sequences (λ = 20, T_sw,r = 0.32 s,
tree step 0.08 s): a touchdown inside the rollout, a swing still open at the horizon, and a leg
already in swing at the root."""

import jax.numpy as jnp
import numpy as np
import pytest

from mcts_jax import contact
from mcts_jax.simulate import swing_time_cost

DT, WEIGHT, REFERENCE = 0.08, 20.0, 0.32
ALL = (True, True, True, True)


def _sequence(*contacts):
    return jnp.asarray([int(contact.contact_index(np.array(c))) for c in contacts])


def _cost(sequence, root):
    return float(swing_time_cost(sequence, root, DT, WEIGHT, REFERENCE))


STANCE_ROOT = contact.ContactState.create(ALL, stance_time=[0.3] * 4)
FL_UP = (False, True, True, True)


def test_a_touchdown_inside_the_rollout_costs_its_deviation():
    # FL swings 3 steps (0.24 s) and lands: 20 · |0.24 − 0.32| = 1.6.
    sequence = _sequence(FL_UP, FL_UP, FL_UP, ALL, ALL, ALL)
    assert _cost(sequence, STANCE_ROOT) == pytest.approx(1.6, abs=1e-5)
    # 4 steps (0.32 s): on the reference, free; 5 steps (0.40 s): 1.6 again.
    assert _cost(_sequence(FL_UP, FL_UP, FL_UP, FL_UP, ALL, ALL), STANCE_ROOT) == \
        pytest.approx(0.0, abs=1e-5)
    assert _cost(_sequence(*[FL_UP] * 5, ALL), STANCE_ROOT) == pytest.approx(1.6, abs=1e-5)


def test_a_swing_open_at_the_horizon_costs_only_its_overrun():
    # Lifted at step 2 and still up at the end: 0.32 s by the horizon — no overrun yet.
    assert _cost(_sequence(ALL, ALL, FL_UP, FL_UP, FL_UP, FL_UP), STANCE_ROOT) == \
        pytest.approx(0.0, abs=1e-5)
    # Shorter than the reference: it may still land on time, so it costs nothing.
    assert _cost(_sequence(ALL, ALL, ALL, ALL, FL_UP, FL_UP), STANCE_ROOT) == \
        pytest.approx(0.0, abs=1e-5)
    # Up for all 6 steps: 0.48 s, 0.16 s over: 3.2.
    assert _cost(_sequence(*[FL_UP] * 6), STANCE_ROOT) == pytest.approx(3.2, abs=1e-5)


def test_a_swing_begun_before_the_root_counts_from_its_liftoff():
    # FR has swung 0.20 s at the root and lands after one more step: 0.28 s → 20 · 0.04 = 0.8.
    root = contact.ContactState.create((True, False, True, True), swing_time=[0, 0.2, 0, 0],
                                       stance_time=[0.3, 0, 0.3, 0.3])
    fr_up = (True, False, True, True)
    assert _cost(_sequence(fr_up, ALL, ALL, ALL), root) == pytest.approx(0.8, abs=1e-5)
    # Two legs: FR lands at 0.28 s (0.8) and FL swings 0.24 s (1.6), summed.
    both = _sequence(fr_up, FL_UP, FL_UP, FL_UP, ALL, ALL)
    assert _cost(both, root) == pytest.approx(2.4, abs=1e-5)


def test_completed_swings_counts_only_swings_begun_and_ended_inside_the_sequence():
    from mcts_gait.bench_objective import completed_swings

    # FL lifts at step 0 and lands at 3 (0.24 s); FR, in swing at the root, lands at step 1 (its
    # swing began before the root: not counted); RL lifts at 4 and is still up at the end.
    root = contact.ContactState.create((True, False, True, True), swing_time=[0, 0.2, 0, 0],
                                       stance_time=[0.3, 0, 0.3, 0.3])
    fl_up = (False, False, True, True)
    sequence = _sequence(fl_up, FL_UP, FL_UP, ALL, (True, True, False, True),
                         (True, True, False, True))
    assert completed_swings(np.asarray(sequence), root, DT) == [pytest.approx(0.24)]
