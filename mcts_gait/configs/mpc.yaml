# Robot, MPC and QP-solver settings (mpc_jax.mpc.MPCSetup). Units SI; legs FL, FR, RL, RR.
# robot: the shipped Aliengo MJCF's single-rigid-body parameters (sim.robot.srb_params computes
# them from any MJCF; the closed loop always does).
robot:
  mass: 24.638                     # kg
  inertia: [0.2461, -0.0005, -0.0150, -0.0005, 0.9691, -0.0006, -0.0150, -0.0006, 1.0032]  # kg m^2
  hip_offsets: [[0.2407, 0.0489, 0.0129], [0.2407, -0.0531, 0.0129], [-0.2391, 0.0489, 0.0129], [-0.2391, -0.0531, 0.0129]]
  foot_lateral_offset: 0.083       # m
  standing_height: 0.3244          # m, CoM
  gravity: 9.81

mpc:
  horizon: 16                      # steps of dt: 0.64 s
  dt: 0.04                         # s
  weight_position: [0.0, 0.0, 1500.0]
  weight_velocity: [200.0, 200.0, 200.0]
  weight_orientation: [500.0, 500.0, 0.0]
  weight_angular_rate: [20.0, 20.0, 50.0]
  weight_force: 0.001
  friction: 0.5
  max_normal_force: 1.0            # x m g
  foothold:
    stance_time: 0.3               # s, Raibert term
    capture_gain: 1.0
    max_offset: 0.1                # m

solver:                            # mpc_jax.admm.Settings (OSQP's names)
  eps_abs: 0.001
  eps_rel: 0.001
  max_iter: 4000
  rho: 3.0e-5
  sigma: 1.0e-6
  alpha: 1.6
  adaptive_rho: true
  adaptive_rho_interval: 10
  check_termination: 10
  scaling: 10
  tail_fraction: 0.125
  large_tail_fraction: 0.5         # the tail fraction of a level of at least 16,384 QPs
  unroll: false
  matmul_precision: highest
  iteration_kernel: auto           # auto (the Pallas step and norms kernels on a GPU from 16,384 QPs), xla or pallas
