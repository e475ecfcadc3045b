"""The robot model: loading an MJCF, the indices the controller needs, and SRB parameters.

Any MJCF whose names follow the Unitree convention loads: a floating base body ``base`` (free
joint), joints ``{FL,FR,RL,RR}_{hip,thigh,calf}_joint`` each driven by one motor, and foot bodies
``{FL,FR,RL,RR}_foot`` holding the foot's collision geom. The project ships its own Aliengo
(``sim/assets/aliengo.xml``). The single-rigid-body mass and inertia of the MPC are computed from
the loaded model at the standing pose (:func:`srb_params`), not typed in.
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import numpy as np

from mpc_jax.robot import LEGS, RobotParams

DEFAULT_MJCF = os.path.join(os.path.dirname(__file__), "assets", "aliengo.xml")
JOINTS = ("hip", "thigh", "calf")
STANDING_JOINTS = (0.0, 0.9, -1.8)          # hip, thigh, calf [rad]


class ModelError(ValueError):
    """The MJCF is missing, unreadable, or does not follow the naming convention."""


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Where the controller's quantities live in a compiled model (legs FL, FR, RL, RR).

    Attributes:
      base_body: body id of the base.
      joints: [4, 3] joint ids of each leg's hip, thigh, calf joints.
      qpos_joints: [4, 3] qpos addresses of the same joints.
      dof_joints: [4, 3] dof (qvel) addresses of the same joints.
      actuators: [4, 3] actuator ids driving them.
      foot_bodies: [4] body ids of the feet.
      foot_geoms: [4] ids of the feet's collision geoms.
      torque_limits: [4, 3] actuator torque limits [N m].
    """

    base_body: int
    joints: np.ndarray
    qpos_joints: np.ndarray
    dof_joints: np.ndarray
    actuators: np.ndarray
    foot_bodies: np.ndarray
    foot_geoms: np.ndarray
    torque_limits: np.ndarray


def load_spec(path: str | os.PathLike | None = None) -> mujoco.MjSpec:
    """The MJCF at ``path`` (default: the shipped Aliengo) as an editable spec."""
    path = DEFAULT_MJCF if path is None else os.fspath(path)
    if not os.path.isfile(path):
        raise ModelError(f"robot model not found: {path}")
    try:
        return mujoco.MjSpec.from_file(path)
    except Exception as err:                      # mujoco raises ValueError with a parse message
        raise ModelError(f"cannot load the robot model {path}: {err}") from err


def index(model: mujoco.MjModel) -> RobotIndex:
    """Looks the conventional names up in ``model``; raises ModelError naming what is missing."""
    def find(kind, name):
        obj_id = mujoco.mj_name2id(model, kind, name)
        if obj_id < 0:
            raise ModelError(f"the robot model has no {kind.name[6:].lower()} named '{name}' "
                             "(expected the Unitree naming: base, FL_hip_joint, ..., FL_foot)")
        return obj_id

    base = find(mujoco.mjtObj.mjOBJ_BODY, "base")
    if model.body_jntnum[base] != 1 or model.jnt_type[model.body_jntadr[base]] != \
            mujoco.mjtJoint.mjJNT_FREE:
        raise ModelError("the body 'base' must have one free joint")
    joints = np.array([[find(mujoco.mjtObj.mjOBJ_JOINT, f"{leg}_{j}_joint") for j in JOINTS]
                       for leg in LEGS])
    actuators = np.full((4, 3), -1)
    for a in range(model.nu):
        matches = np.argwhere(joints == model.actuator_trnid[a, 0])
        if len(matches):
            actuators[tuple(matches[0])] = a
    if (actuators < 0).any():
        missing = [f"{LEGS[i]}_{JOINTS[j]}_joint" for i, j in np.argwhere(actuators < 0)]
        raise ModelError(f"no actuator drives the joints {missing}")
    feet = np.array([find(mujoco.mjtObj.mjOBJ_BODY, f"{leg}_foot") for leg in LEGS])
    foot_geoms = []
    for leg, body in zip(LEGS, feet, strict=True):
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body
                 and model.geom_contype[g] | model.geom_conaffinity[g]]
        if not geoms:
            raise ModelError(f"the body '{leg}_foot' has no collision geom")
        foot_geoms.append(geoms[0])
    limits = np.abs(model.actuator_ctrlrange[actuators]).max(axis=-1)
    return RobotIndex(base, joints, model.jnt_qposadr[joints], model.jnt_dofadr[joints],
                      actuators, feet, np.array(foot_geoms), limits)


def compile_world(path: str | os.PathLike | None, terrain, timestep: float):
    """The robot of ``path`` (None: the shipped Aliengo) on ``terrain`` (a ``sim.terrain.Terrain``)
    at ``timestep``: (compiled model, its RobotIndex, single-rigid-body RobotParams)."""
    spec = load_spec(path)
    terrain.add_to(spec)
    spec.option.timestep = timestep
    model = spec.compile()
    robot = index(model)
    return model, robot, srb_params(model, robot)


def standing_qpos(model: mujoco.MjModel, robot: RobotIndex,
                  ground_height: float = 0.0) -> np.ndarray:
    """qpos of the robot standing with joints (0, 0.9, −1.8) and its feet on the ground."""
    qpos = model.qpos0.copy()
    for leg in range(4):
        qpos[robot.qpos_joints[leg]] = STANDING_JOINTS
    base = model.jnt_qposadr[model.body_jntadr[robot.base_body]]
    qpos[base:base + 7] = [0, 0, 1.0, 1, 0, 0, 0]
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    lowest = min(data.xpos[f][2] - model.geom_size[g][0]
                 for f, g in zip(robot.foot_bodies, robot.foot_geoms, strict=True))
    qpos[base + 2] = 1.0 - lowest + ground_height
    return qpos


def euler_angles(quat, xp=np):
    """ZYX Euler angles (roll, pitch, yaw) [3] of a unit quaternion (w, x, y, z) [4]; ``xp`` is
    ``numpy`` (the C loop) or ``jax.numpy`` (the MJX loop)."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    roll = xp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = xp.arcsin(xp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return xp.stack([roll, pitch, yaw])


def srb_params(model: mujoco.MjModel, robot: RobotIndex | None = None) -> RobotParams:
    """RobotParams from the model: total mass, composite inertia about the CoM (base frame) and
    hip positions relative to the CoM, at the standing pose."""
    robot = index(model) if robot is None else robot
    data = mujoco.MjData(model)
    data.qpos[:] = standing_qpos(model, robot)
    mujoco.mj_forward(model, data)
    bodies = [b for b in range(1, model.nbody) if _descends(model, b, robot.base_body)]
    mass = float(sum(model.body_mass[b] for b in bodies))
    com = data.subtree_com[robot.base_body].copy()
    base_rotation = data.xmat[robot.base_body].reshape(3, 3)
    inertia = np.zeros((3, 3))
    for b in bodies:
        rotation = data.ximat[b].reshape(3, 3)           # inertial frame → world
        local = rotation @ np.diag(model.body_inertia[b]) @ rotation.T
        d = data.xipos[b] - com
        inertia += local + model.body_mass[b] * (d @ d * np.eye(3) - np.outer(d, d))
    inertia = base_rotation.T @ inertia @ base_rotation
    hips = (data.xanchor[robot.joints[:, 0]] - com) @ base_rotation
    thighs = (data.xanchor[robot.joints[:, 1]] - com) @ base_rotation
    lateral = float(np.mean(np.abs(thighs[:, 1] - hips[:, 1])))
    gravity = float(-model.opt.gravity[2])
    inertia = 0.5 * (inertia + inertia.T)
    return RobotParams(mass=mass, inertia=tuple(float(v) for v in inertia.reshape(-1)),
                       hip_offsets=tuple(tuple(float(v) for v in h) for h in hips),
                       foot_lateral_offset=lateral, standing_height=float(com[2]),
                       gravity=gravity)


def _descends(model, body, ancestor):
    while body > 0:
        if body == ancestor:
            return True
        body = model.body_parentid[body]
    return False
