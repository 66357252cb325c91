"""Scene assembly (Franka Panda + table + a task's parts) and the Cartesian IK controller.

The scene is built from MJCF text: `panda.xml` (see assets/panda/README.md) and the task's own MJCF
fragment are merged section by section into a scene with a table whose top surface is the plane z = 0
and the robot base at the world origin.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

ASSETS_DIR = Path(__file__).parent / "assets"
PANDA_XML = ASSETS_DIR / "panda" / "panda.xml"

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
HOME_QPOS = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
EE_SITE = "tcp"
# Orientation of the TCP at HOME_QPOS: fingers pointing straight down, hand x along world x.
NEUTRAL_QUAT = np.array([0.0, 1.0, 0.0, 0.0])
MAX_GRIPPER_WIDTH = 0.08

# 16 substeps per 10 Hz control step. MuJoCo keeps every constraint's time constant >= 2 timesteps, so
# the parts' and the thread's 4 ms solref act as 12.5 ms.
PHYSICS_TIMESTEP = 0.00625
CONTROL_HZ = 10

_SCENE_TEMPLATE = """
<mujoco model="franka_assembly">
  <compiler angle="radian" meshdir="{meshdir}"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="3"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{offsize}" offheight="{offsize}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <material name="table_mat" rgba="0.55 0.45 0.35 1"/>
    <material name="floor_mat" rgba="0.3 0.32 0.35 1"/>
    <material name="fixture_mat" rgba="0.25 0.3 0.4 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" material="floor_mat" contype="0" conaffinity="0"/>
    <geom name="table_visual" type="box" pos="0.35 0 -0.025" size="0.6 0.6 0.025" material="table_mat" contype="0" conaffinity="0"/>
    <!-- collision with the table top is a plane: far cheaper than a box touching every part -->
    <geom name="table" type="plane" size="0.6 0.6 0.01" pos="0.35 0 0" rgba="0 0 0 0" group="3" friction="0.5 0.005 0.0001" contype="1" conaffinity="3"/>
    <camera name="front" pos="{front_pos}" xyaxes="{front_xyaxes}" fovy="50"/>
  </worldbody>
</mujoco>
"""
FRONT_CAMERA_POS = np.array([1.35, 0.0, 0.8])
FRONT_CAMERA_TARGET = np.array([0.42, 0.0, 0.12])


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _merge_mjcf(scene: ET.Element, fragment: ET.Element) -> None:
    """Append the children of each top-level section of `fragment` to the same section of `scene`; the
    attributes of an `<option>` section override the scene's (e.g. a task's solver settings)."""
    for section in fragment:
        if section.tag == "compiler":
            continue
        target = scene.find(section.tag)
        if target is None:
            target = ET.SubElement(scene, section.tag)
        if section.tag == "option":
            target.attrib.update(section.attrib)
        target.extend(list(section))


def build_model(task_mjcf: str, image_size: int = 224) -> mujoco.MjModel:
    """Compile the scene: table + Panda + the task's MJCF fragment (a `<mujoco>` document)."""
    scene = ET.fromstring(
        _SCENE_TEMPLATE.format(
            meshdir=str(PANDA_XML.parent / "meshes"),
            timestep=PHYSICS_TIMESTEP,
            offsize=max(640, int(image_size)),
            front_pos=" ".join(map(str, FRONT_CAMERA_POS)),
            front_xyaxes=_look_at_xyaxes(FRONT_CAMERA_POS, FRONT_CAMERA_TARGET),
        )
    )
    _merge_mjcf(scene, ET.parse(PANDA_XML).getroot())
    _merge_mjcf(scene, ET.fromstring(task_mjcf))
    return mujoco.MjModel.from_xml_string(ET.tostring(scene, encoding="unicode"))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion."""
    q = q if q[0] >= 0 else -q
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return np.zeros(3)
    return q[1:] / s * 2.0 * np.arctan2(s, q[0])


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * v / angle])


def _rotation_error(target, current) -> np.ndarray:
    """Rotation vector (world frame) of target * conj(current), both unit quaternions (w, x, y, z) as
    lists: `quat_to_rotvec(quat_mul(target, quat_conj(current)))` in plain float arithmetic (the IK
    needs it twice a step and numpy's per-call overhead dominates on 4-vectors)."""
    tw, tx, ty, tz = target
    cw, cx, cy, cz = current
    w = tw * cw + tx * cx + ty * cy + tz * cz
    vx = -tw * cx + tx * cw - ty * cz + tz * cy
    vy = -tw * cy + tx * cz + ty * cw - tz * cx
    vz = -tw * cz - tx * cy + ty * cx + tz * cw
    if w < 0:
        w, vx, vy, vz = -w, -vx, -vy, -vz
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    if s < 1e-12:
        return np.zeros(3)
    k = 2.0 * math.atan2(s, w) / s
    return np.array([vx * k, vy * k, vz * k])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class PandaArm:
    """Index bookkeeping, state read-out and the damped-least-squares IK of the Panda in a scene."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        self.arm_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in ARM_JOINTS])
        self.arm_dof = np.array([model.jnt_dofadr[model.joint(j).id] for j in ARM_JOINTS])
        self.finger_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in FINGER_JOINTS])
        self.arm_ctrl = np.array([model.actuator(f"{j}_servo").id for j in ARM_JOINTS])
        # The servos' setpoints are their activations (integrators, see panda.xml), declared consecutively:
        # slices write ctrl and act faster than index arrays.
        self.arm_act = model.actuator_actadr[self.arm_ctrl]
        assert (np.diff(self.arm_ctrl) == 1).all() and (np.diff(self.arm_act) == 1).all()
        self.arm_ctrl_slice = slice(int(self.arm_ctrl[0]), int(self.arm_ctrl[-1]) + 1)
        self.arm_act_slice = slice(int(self.arm_act[0]), int(self.arm_act[-1]) + 1)
        self.gripper_ctrl = model.actuator("panda_hand_actuator").id
        self.site = model.site(EE_SITE).id
        self.hand_body = model.body("panda_hand").id
        ranges = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS]]
        self.q_low, self.q_high = ranges[:, 0] + 0.02, ranges[:, 1] - 0.02
        self._ik_data = mujoco.MjData(model)
        self._err, self._quat, self._jac = np.empty(6), np.empty(4), np.empty((6, 7))
        self._eye6 = np.eye(6)
        # the arm's joints come first and in order in every scene (panda.xml is merged before the task)
        assert (np.diff(self.arm_qpos) == 1).all() and (np.diff(self.arm_dof) == 1).all()
        self.arm_qpos_slice = slice(int(self.arm_qpos[0]), int(self.arm_qpos[-1]) + 1)
        self.arm_dof_slice = slice(int(self.arm_dof[0]), int(self.arm_dof[-1]) + 1)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.robot_bodies = {
            b for b in range(model.nbody) if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b).startswith("panda_")
        }

    def reset(self, qpos: np.ndarray = HOME_QPOS, gripper_open: bool = True) -> None:
        d = self.data
        d.qpos[self.arm_qpos] = qpos
        d.qpos[self.finger_qpos] = MAX_GRIPPER_WIDTH / 2 if gripper_open else 0.0
        d.act[self.arm_act] = qpos  # servo setpoints
        d.ctrl[self.arm_ctrl] = 0.0  # setpoint rates
        d.ctrl[self.gripper_ctrl] = 1.0 if gripper_open else 0.0

    def ee_pose(self, data: mujoco.MjData | None = None) -> tuple[np.ndarray, np.ndarray]:
        d = self.data if data is None else data
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.site])
        return d.site_xpos[self.site].copy(), quat

    def ee_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.site, vel, 0)
        return vel[3:], vel[:3]

    def gripper_width(self) -> float:
        return float(self.data.qpos[self.finger_qpos].sum())

    def _solve_spd(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """x = a^-1 b for a symmetric positive definite 6x6 a (MuJoCo's Cholesky: far less call overhead
        than numpy.linalg.solve on such small systems)."""
        mujoco.mju_cholFactor(a, 0.0)
        x = np.empty(6)
        mujoco.mju_cholSolve(x, a, b)
        return x

    def solve_ik(
        self, target_pos: np.ndarray, target_quat: np.ndarray, iterations: int = 2, damping: float = 0.03
    ) -> np.ndarray:
        """Joint angles that bring the TCP to (target_pos, target_quat), from the current configuration.

        Damped least squares on the 6-D pose error (position in m, rotation vector in rad) with a small
        null-space pull towards HOME_QPOS so the redundant elbow stays in a well-conditioned posture.
        """
        m, d, arm, dofs = self.model, self._ik_data, self.arm_qpos_slice, self.arm_dof_slice
        d.qpos[:] = self.data.qpos
        q = d.qpos[arm].copy()
        err, quat, jac = self._err, self._quat, self._jac
        target_quat = target_quat.tolist()
        lam = self._eye6 * damping**2
        for _ in range(iterations):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err[:3] = target_pos - d.site_xpos[self.site]
            mujoco.mju_mat2Quat(quat, d.site_xmat[self.site])
            err[3:] = _rotation_error(target_quat, quat.tolist())
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site)
            jac[:3], jac[3:] = self._jacp[:, dofs], self._jacr[:, dofs]
            pull = 0.03 * (HOME_QPOS - q)  # null-space posture pull
            j = jac
            for _ in range(2):
                # DLS with a null-space posture term: dq = p + J^T (J J^T + lambda^2 I)^-1 (err - J p).
                dq = pull + j.T @ self._solve_spd(j @ j.T + lam, err - j @ pull)
                step = q + dq
                blocked = ((step < self.q_low) & (dq < 0)) | ((step > self.q_high) & (dq > 0))
                if not blocked.any():
                    break
                # Joints that the step would drive past a limit are frozen (zero Jacobian column and pull)
                # and the step re-solved, so the other joints take over instead of stalling at the limit.
                j, pull = j * ~blocked, pull * ~blocked
            q = np.minimum(np.maximum(q + dq, self.q_low), self.q_high)
            d.qpos[arm] = q
        return q
