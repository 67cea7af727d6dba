"""The FR3 scene, built with MjSpec from franky-sim's FR3 + Franka hand assets.

What changes against franky-sim's fr3.xml, and why:
- The arm's position servos become torque motors (ctrl = joint torque, FR3 limits 87/12 Nm):
  the FR3's torque interface takes torques without gravity.
- Every robot body gets `gravcomp = 1`: the sim compensates the robot's gravity itself, as
  the FR3 does inside its torque interface.
- Joint friction (frictionloss) is scaled by `FRICTION_RESIDUAL`, default 0: the real FR3
  compensates joint friction inside its torque interface, and the MJCF's friction (1.14 Nm
  on joints 1-4) would show stiction at low stiffness that the real robot does not. Joint
  damping and rotor armature stay as in the MJCF.
- The finger joints get no frictionloss: in the MJCF they inherit the arm's 1.14 Nm default
  (1.14 N on a slide joint), more than the hand's servo pushes near closure (~1 N per finger
  on a 4 cm object), so the fingers crept shut over seconds and squeezed with almost no force.
  The Franka hand's own controller hides its gear friction, like the FR3 does for the arm.
- Physics at 1 kHz (the FR3 control rate) instead of the file's 500 Hz.
- Added: a TCP site (hand + 0.1034 m along its z axis, the Franka hand's TCP), a 6-axis F/T
  sensor at the flange/hand interface, the cameras `front`, `side` (fixed) and `wrist` (on
  the hand), a table; the task adds its own objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.resources import files

import mujoco
import numpy as np

from shared import se3
from shared.fr3 import GRIPPER_MAX_M, JOINT_NAMES, TAU_MAX

ARM_JOINTS = JOINT_NAMES
TORQUE_LIMITS = np.array(TAU_MAX)
TCP_OFFSET = 0.1034
FRICTION_RESIDUAL = 0.0
TIMESTEP = 0.001
GRIPPER_MAX_WIDTH = GRIPPER_MAX_M
DEFAULT_GRASP_FORCE = 70.0  # N, the Franka hand's continuous grasp force
GRIPPER_SERVO_SCALE = 10.0
CAMERAS = ("front", "side", "wrist")
TABLE_HEIGHT = 0.0  # the table top is the robot base plane; objects stand on it
# A configuration with the TCP pointing straight down in front of the robot (IK seed).
READY_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, np.pi / 4])


def _assets():
    return files("franky_sim") / "assets"


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """Quaternion (w, x, y, z) of a MuJoCo camera at `eye` looking at `target` (cameras look along -z)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    back = eye - target
    z = back / np.linalg.norm(back)
    x = se3.cross(np.asarray(up, dtype=float), z)
    x /= np.linalg.norm(x)
    y = se3.cross(z, x)
    return se3.rot_to_quat(np.column_stack([x, y, z])).tolist()


# What the cameras draw of the FR3: its collision geometry (geom group 3, 3.2k faces) or its
# visual meshes (group 2, 241k faces); groups 0-1 are the table and the task's objects. On a CPU
# renderer (Mesa llvmpipe) a frame's cost is the arm's faces: ~1 ms collision, ~19 ms visual, at
# any image size up to 224x224, with hardly a visible difference at a policy's resolution. The
# recorder and the sim render alike, so a policy sees in deployment what it was trained on.
CAMERA_GEOMS: dict[str, tuple[int, ...]] = {"collision": (0, 1, 3), "visual": (0, 1, 2)}


@dataclass(frozen=True)
class SceneOptions:
    width: int = 224
    height: int = 224
    camera_geoms: str = "collision"  # a key of CAMERA_GEOMS
    grasp_force: float = DEFAULT_GRASP_FORCE
    friction_residual: float = FRICTION_RESIDUAL


def fr3_spec(options: SceneOptions = SceneOptions()) -> mujoco.MjSpec:
    """The robot, table, sensor, TCP and cameras; tasks add objects to the returned spec."""
    root = _assets()
    spec = mujoco.MjSpec.from_file(str(root / "fr3.xml"))
    spec.meshdir = str(root / "meshes")
    spec.option.timestep = TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # better contact friction for wiping and pivoting
    spec.visual.global_.offwidth = max(options.width, 640)
    spec.visual.global_.offheight = max(options.height, 480)
    # No multisampling: at 224x224 it barely changes the image and more than doubles the CPU
    # (Mesa) render time, 42 -> 18 ms a frame here.
    spec.visual.quality.offsamples = 0

    for act in list(spec.actuators):
        if act.name in ARM_JOINTS:
            spec.delete(act)
    for name, limit in zip(ARM_JOINTS, TORQUE_LIMITS, strict=True):
        m = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        m.ctrllimited = True
        m.ctrlrange = [-limit, limit]
        m.gainprm[0] = 1.0
    hand_act = spec.actuator("hand")
    # The MJCF's width servo (100 N/m on the mean finger travel) squeezes a held object with a
    # few newtons at most; the Franka hand grasps with up to 70 N. A stiffer servo lets the
    # force limit, not the servo, bound the grasp, as on the real hand.
    hand_act.gainprm[0] *= GRIPPER_SERVO_SCALE
    hand_act.biasprm[1] *= GRIPPER_SERVO_SCALE
    hand_act.biasprm[2] *= GRIPPER_SERVO_SCALE
    hand_act.forcerange = [-options.grasp_force, options.grasp_force]
    for key in spec.keys:
        key.ctrl = [0.0] * 7 + [255.0]

    for body in spec.bodies:
        if body.name.startswith("fr3_link") or body.name in ("hand", "left_finger", "right_finger"):
            body.gravcomp = 1.0
    for joint in spec.joints:
        if joint.name in ARM_JOINTS:
            joint.frictionloss = joint.frictionloss * options.friction_residual
        elif joint.name in ("finger_joint1", "finger_joint2"):
            joint.frictionloss = 0.0

    hand = spec.body("hand")
    hand.add_site(name="ft_site", pos=[0.0, 0.0, 0.0])
    hand.add_site(name="tcp", pos=[0.0, 0.0, TCP_OFFSET], size=[0.005, 0, 0], rgba=[1, 0, 0, 0.5])
    spec.add_sensor(
        name="ft_force", type=mujoco.mjtSensor.mjSENS_FORCE, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site"
    )
    spec.add_sensor(
        name="ft_torque", type=mujoco.mjtSensor.mjSENS_TORQUE, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site"
    )
    hand.add_camera(
        name="wrist", pos=[0.09, 0.0, -0.01], quat=look_at([0.09, 0, -0.01], [0, 0, 0.16], up=[1, 0, 0]), fovy=75
    )

    world = spec.worldbody
    # No shadow casting: shadow maps dominate CPU (Mesa) rendering time.
    world.add_light(pos=[0.5, 0.0, 2.0], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8], castshadow=False)
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.8, 0.8, 0.02],
        pos=[0.5, 0.0, TABLE_HEIGHT - 0.02],
        rgba=[0.55, 0.45, 0.35, 1.0],
        friction=[0.8, 0.005, 0.0001],
    )
    world.add_camera(name="front", pos=[1.35, 0.0, 0.65], quat=look_at([1.35, 0, 0.65], [0.45, 0, 0.1]), fovy=55)
    world.add_camera(name="side", pos=[0.5, -0.95, 0.55], quat=look_at([0.5, -0.95, 0.55], [0.5, 0, 0.1]), fovy=55)
    return spec


@dataclass(frozen=True)
class Ids:
    """Indices into the compiled model that the sim reads every step."""

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    arm_act: np.ndarray
    hand_act: int
    finger_qpos: np.ndarray
    tcp_site: int
    ft_site: int
    hand_body: int
    ft_force_adr: int
    ft_torque_adr: int

    @classmethod
    def of(cls, model: mujoco.MjModel) -> Ids:
        joints = [model.joint(n) for n in ARM_JOINTS]
        return cls(
            arm_qpos=np.array([j.qposadr[0] for j in joints]),
            arm_dof=np.array([j.dofadr[0] for j in joints]),
            arm_act=np.array([model.actuator(n).id for n in ARM_JOINTS]),
            hand_act=model.actuator("hand").id,
            finger_qpos=np.array([model.joint(n).qposadr[0] for n in ("finger_joint1", "finger_joint2")]),
            tcp_site=model.site("tcp").id,
            ft_site=model.site("ft_site").id,
            hand_body=model.body("hand").id,
            ft_force_adr=model.sensor("ft_force").adr[0],
            ft_torque_adr=model.sensor("ft_torque").adr[0],
        )
