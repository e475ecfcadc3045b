# The paper's vanilla planner (tree dt 0.08 s, M = 120 rollouts a node, horizon 0.64 s) in the
# control loop in real time on one GPU: each plan must finish within the 80 ms budget of
# 12.5 Hz replanning (sim.realtime), the rest as in the demo (0.3 m/s, 150 N x 100 ms pushes
# every 3 s). `mcts-gait run --config realtime-gpu --device gpu`. On one H100 (2026-12-15):
# 20 s, 243 plans, median 46.9 ms, p95 59.9 ms, 99 % reached the horizon, none over budget.
# On a CPU the budget holds one expansion; there the real-time planner is `--planner hybrid`.
model: ""                          # MJCF path; empty: the shipped sim/assets/aliengo.xml

mpc:
  horizon: 16                      # x dt = 0.64 s, the planner's horizon
  dt: 0.04

solver:                            # mpc_jax.mpc.MPC_SOLVER, but for:
  max_iter: 200                    # a warm-started control-loop solve needs far fewer

planner:
  tree_dt: 0.08
  horizon: 0.64
  rollouts: 120
  parallel_expansions: 8           # K nodes selected (virtual loss) and expanded a step
  max_expansions: 96               # a pushed root needs about 72 at K = 8
  rollout_buckets: [120, 480, 960] # few solve sizes: on a GPU 240 QPs cost what 1,920 do

sim:
  duration: 20.0
  realtime: true                   # plan within the 80 ms budget, as on the robot
  gait: mcts
  forward: 0.3
  push:
    force: 150.0
    duration: 0.1
    interval: 3.0
    swing_phase: 0.0

terrain:
  kind: flat
