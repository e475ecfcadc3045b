"""The action-policy planner: successive queries masked by the timing rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcts_jax import contact, policy, search
from tests.test_planner import CONFIG, SETUP, roots


def preference(params, features):
    """Fixed logits: contact k scores params[k], whatever the node."""
    return jnp.broadcast_to(params, (features.shape[0], contact.NUM_CONTACTS))


def test_the_policy_takes_its_most_likely_feasible_contact_at_every_step():
    # Prefers flight (all legs up, contact 0), then every leg down (15), then the rest in
    # order: from most roots flight is infeasible at first (legs that just touched down).
    logits = jnp.asarray([10.0, *range(1, 15), 9.0])
    for seed in range(4):
        root = roots(1, seed=seed)[0]
        result = policy.plan(jax.random.key(0), root, logits, config=CONFIG, setup=SETUP,
                             policy_fn=preference)
        assert int(result.status) == search.Status.CONVERGED and int(result.qps) == 0
        state, log_probability = root.timers, 0.0
        for step in np.asarray(result.sequence):
            index = int(contact.contact_index(jnp.asarray(step)))
            feasible = np.asarray(contact.feasible_contacts(state, CONFIG.timing))
            assert feasible[index]
            wanted = int(np.argmax(np.where(feasible, np.asarray(logits), -np.inf)))
            assert index == wanted
            masked = np.where(feasible, np.asarray(logits), -np.inf)
            log_probability += masked[index] - np.log(np.exp(masked - masked.max()).sum()) \
                - masked.max()
            state = contact.advance(state, jnp.asarray(step), CONFIG.tree_dt)
        np.testing.assert_allclose(float(result.cost), -log_probability, rtol=1e-5)


def test_a_bad_root_fails_and_holds_the_current_contact():
    root = roots(1, seed=6)[0]
    bad = root._replace(problem=root.problem._replace(state=root.problem.state.at[0].set(
        jnp.inf)))
    result = policy.plan(jax.random.key(0), bad, jnp.zeros(16), config=CONFIG, setup=SETUP,
                         policy_fn=preference)
    assert int(result.status) == search.Status.FAILED and not np.isfinite(float(result.cost))
    np.testing.assert_array_equal(result.sequence, np.broadcast_to(root.timers.contact, (3, 4)))


def test_the_control_loop_runs_an_action_policy_checkpoint(tmp_path):
    from flax import nnx

    from mcts_jax import value
    from sim import loop
    from sim.config import load_run_config
    from train.model import PolicyNetwork
    from train.train import CheckpointError, save

    depth = search.PlannerConfig().depth
    network = PolicyNetwork(value.feature_size(depth), hidden=32, layers=1, dropout=0.0,
                            rngs=nnx.Rngs(0))
    save(str(tmp_path / "ap"), 0, network, None, {
        "architecture": {"model": "ap", "features": value.feature_size(depth), "hidden": 32,
                         "layers": 1, "dropout": 0.0}, "depth_limit": depth})
    config = load_run_config(overrides=[
        "sim.gait=policy", f"sim.policy={tmp_path / 'ap'}", "sim.realtime=true",
        "sim.settle_time=0.3", "sim.duration=1.3", "sim.push.force=0"])
    simulation = loop.Simulation(config)
    simulation.warm_up()
    plans = simulation.run(str(tmp_path / "log")).read("plans")
    assert len(plans["time"]) == 13                                    # 1 s at 12.5 Hz
    assert not plans["fallback"].any()
    assert np.all(plans["status"] == search.Status.CONVERGED)
    wrong = load_run_config(overrides=["sim.gait=mcts", f"sim.value_function={tmp_path / 'ap'}"])
    with pytest.raises(CheckpointError, match="holds an action policy"):
        loop.Simulation(wrong)
