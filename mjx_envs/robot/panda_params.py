"""Published Franka Emika Panda parameters, as plain numbers (no MuJoCo here).

Every number is a physical fact taken from a cited source; `panda.py` turns them into an MjSpec and
documents the modelling choices. Frames follow Franka's modified (Craig) Denavit-Hartenberg
convention, which is also the frame convention of the dynamic identification below, so inertial
parameters can be used in the link frames without conversion.

Sources:
  [FCI] Franka Control Interface documentation, "Robot and interface specifications": modified DH
    parameters (a_{i-1}, d_i, alpha_{i-1}) of joints 1-7 and of the flange (d = 0.107 m), joint
    position limits, and the hand mounting (rotated -pi/4 about the flange z axis).
  [GAZ] C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, "Dynamic Identification of
    the Franka Emika Panda Robot With Retrieval of Feasible Parameters Using Penalty-Based
    Optimization", IEEE Robotics and Automation Letters 4(4), 2019: mass, centre of mass and inertia
    tensor (about the COM, in the DH link frame) of links 1-7, identified without the hand.
  [HAND] Franka Hand product data: mass about 0.73 kg, stroke 2 x 40 mm; finger slide origin
    0.0584 m from the flange (FCI end-effector frame description).
  [RS] robosuite 1.4 Panda and PandaGripper, as summarised in shared/specs/libero.md section 4: arm
    joint damping, motor torque limits, finger servo gains, finger joint damping/armature/friction
    loss, grip site offset and the initial joint configuration used by LIBERO.
"""

from __future__ import annotations

import math

# [FCI] Modified DH rows (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7. Frame i is
# reached from frame i-1 by RotX(alpha) TransX(a) RotZ(theta_i) TransZ(d).
DH_PARAMS: tuple[tuple[float, float, float], ...] = (
  (0.0, 0.333, 0.0),
  (0.0, 0.0, -math.pi / 2),
  (0.0, 0.316, math.pi / 2),
  (0.0825, 0.0, math.pi / 2),
  (-0.0825, 0.384, -math.pi / 2),
  (0.0, 0.0, math.pi / 2),
  (0.088, 0.0, math.pi / 2),
)
# [FCI] The flange is 0.107 m along joint 7's axis; the hand is mounted rotated -pi/4 about it.
FLANGE_D = 0.107
HAND_YAW = -math.pi / 4

# [FCI] Joint position limits [rad].
JOINT_LIMITS: tuple[tuple[float, float], ...] = (
  (-2.8973, 2.8973),
  (-1.7628, 1.7628),
  (-2.8973, 2.8973),
  (-3.0718, -0.0698),
  (-2.8973, 2.8973),
  (-0.0175, 3.7525),
  (-2.8973, 2.8973),
)

# [GAZ] Link inertial parameters: mass [kg], COM [m] in the DH link frame, and the inertia tensor
# about the COM as (ixx, iyy, izz, ixy, ixz, iyz) [kg m^2] (MuJoCo's `fullinertia` order).
LINK_MASS: tuple[float, ...] = (
  4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522,
)
LINK_COM: tuple[tuple[float, float, float], ...] = (
  (3.875e-03, 2.081e-03, -4.762e-02),
  (-3.141e-03, -2.872e-02, 3.495e-03),
  (2.7518e-02, 3.9252e-02, -6.6502e-02),
  (-5.317e-02, 1.04419e-01, 2.7454e-02),
  (-1.1953e-02, 4.1065e-02, -3.8437e-02),
  (6.0149e-02, -1.4117e-02, -1.0517e-02),
  (1.0517e-02, -4.252e-03, 6.1597e-02),
)
LINK_INERTIA: tuple[tuple[float, float, float, float, float, float], ...] = (
  (7.0337e-01, 7.0661e-01, 9.1170e-03, -1.3900e-04, 6.7720e-03, 1.9169e-02),
  (7.9620e-03, 2.8110e-02, 2.5995e-02, -3.9250e-03, 1.0254e-02, 7.0400e-04),
  (3.7242e-02, 3.6155e-02, 1.0830e-02, -4.7610e-03, -1.1396e-02, -1.2805e-02),
  (2.5853e-02, 1.9552e-02, 2.8323e-02, 7.7960e-03, -1.3320e-03, 8.6410e-03),
  (3.5549e-02, 2.9474e-02, 8.6270e-03, -2.1170e-03, -4.0370e-03, 2.2900e-04),
  (1.9640e-03, 4.3540e-03, 5.4330e-03, 1.0900e-04, -1.1580e-03, 3.4100e-04),
  (1.2516e-02, 1.0027e-02, 4.8150e-03, -4.2800e-04, -1.1960e-03, -7.4100e-04),
)

# [HAND] Hand mass and finger geometry.
HAND_MASS = 0.73
FINGER_MASS = 0.015  # per finger; small enough that only the servo and armature matter
FINGER_ORIGIN_Z = 0.0584  # finger slide origin above the flange, along the hand z axis
FINGER_STROKE = 0.04  # per finger

# [RS] Simulation parameters of robosuite's Panda as used by LIBERO.
ARM_DAMPING: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01)
TORQUE_LIMITS: tuple[float, ...] = (80.0, 80.0, 80.0, 80.0, 80.0, 12.0, 12.0)
# Ours, not [RS] (robosuite's arm has none): reflected rotor inertia of the geared joint drives
# [kg m^2], which [GAZ]'s rigid-body parameters leave out. It matters for OSC_POSE's decoupled
# position/orientation scheme: with [GAZ]'s light distal links alone, a 21 cm straight move with
# zero rotation command turns the hand by 42 deg; with 0.1 per joint by 5.8 deg, close to the
# 5.9 deg of robosuite's (placeholder, heavy) link inertias that LIBERO's demos were recorded with.
ARM_ARMATURE = 0.1
FINGER_KP = 1000.0
FINGER_FORCE_LIMIT = 20.0
# Finger slide damping, armature and friction loss: with kp 1000 and 1 N of friction loss the
# fingers settle about 1 mm short of fully open, as observed in LIBERO (open qpos ~ +-0.0387).
FINGER_DAMPING = 100.0
FINGER_ARMATURE = 1.0
FINGER_FRICTIONLOSS = 1.0
GRIP_SITE_Z = 0.097  # grip site above the gripper base (the hand frame)
# Pad friction as robosuite's. Known MJX problem (2026-12-12): contact friction 2 (MuJoCo takes the
# max of the pair, so every pad contact) in LIBERO's elliptic cones with impratio 20 injects energy
# into a pinched 0.1 kg grocery box under MJX-JAX (float32, 8 Newton iterations; 50 did not help in
# a constructed pinch): LIBERO-Object alphabet soup states 0-7 shot the can out of the closing
# fingers at up to 6.9 m/s in 6 of 8 episodes (2 succeeded). With pad-contact friction 1, or with
# impratio 1, the same 8 peak at 0.8 m/s and all succeed. Friction 1 on the pads themselves costs
# the Spatial bowl rim grasps (5 of 8 test episodes instead of 8), so the fix is on the grocery
# side: geom priority on the groceries and the basket (`objects.groceries.PINCH_PRIORITY`) makes
# their own friction (0.95) govern their pad contacts (the same 8 episodes: 8 successes).
PAD_FRICTION = (2.0, 0.05, 1e-4)

# [RS] LIBERO's nominal joints (`mounted_panda.py`); the OSC nullspace term pulls toward these.
INIT_ARM_QPOS: tuple[float, ...] = (0.0, -0.1610, 0.0, -2.4446, 0.0, 2.2268, math.pi / 4)
INIT_FINGER_QPOS: tuple[float, float] = (0.020833, -0.020833)
