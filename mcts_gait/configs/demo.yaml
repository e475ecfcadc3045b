# The README's demo: the Aliengo walking at 0.3 m/s on flat ground under the MCTS planner
# (M = 5 rollouts per node, capped search), pushed sideways with 150 N for 100 ms every 3 s.
# Sections map onto sim.config.RunConfig; unknown keys are errors.
model: ""                          # MJCF path; empty: the shipped sim/assets/aliengo.xml

mpc:
  horizon: 16                      # x dt = 0.64 s, the planner's horizon
  dt: 0.04

solver:                            # mpc_jax.mpc.MPC_SOLVER, but for:
  max_iter: 200                    # a warm-started control-loop solve needs far fewer

planner:
  tree_dt: 0.08
  horizon: 0.64
  rollouts: 5
  max_expansions: 40

sim:
  duration: 8.0
  gait: mcts                       # or trot
  forward: 0.3
  push:
    force: 150.0
    duration: 0.1
    interval: 3.0
    swing_phase: 0.0

terrain:
  kind: flat
