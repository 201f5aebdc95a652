"""A Franka Panda written from Franka's published modified-DH parameters, as MJCF.

Notation: q (7,) arm joint angles, radians; lengths in metres, world z up.

Franka's parameters (Craig's modified DH: frame i = RotX(alpha_{i-1}) TransX(a_{i-1})
RotZ(theta_i) TransZ(d_i)), rows (a_{i-1}, d_i, alpha_{i-1}):
  J1 (0, 0.333, 0)      J2 (0, 0, -pi/2)     J3 (0, 0.316, pi/2)    J4 (0.0825, 0, pi/2)
  J5 (-0.0825, 0.384, -pi/2)   J6 (0, 0, pi/2)   J7 (0.088, 0, pi/2);  flange d = 0.107,
  the hand rotated -pi/4 about the flange's z, its tool point (TCP) 0.1034 further along z.
A child body i therefore sits at pos = (a, -d sin(alpha), d cos(alpha)) with
quat = RotX(alpha) in its parent's frame, and its hinge turns about its own z.

Collision geometry is capsules and spheres only (analytic in MJX and smooth barriers): a
capsule per link segment between consecutive joint frames, a capsule across the hand and
one per finger. The link radii are approximations of the real link envelopes (about 6 cm
on the upper arm and forearm), not Franka's meshes. The fingers are slide joints (0 to
0.04 m each). The arm is driven kinematically by `jaxsafe.scenes.tabletop.controller`, so the
joints carry a large armature: contact impulses barely move them before the controller
rewrites them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DH",
    "FLANGE_D",
    "TCP_OFFSET",
    "JOINT_LIMITS",
    "HOME_Q",
    "FINGER_MAX",
    "ARM_CAPSULES",
    "arm_mjcf",
]

# (a_{i-1}, d_i, alpha_{i-1}) per joint, metres and radians (Franka's documentation).
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
TCP_OFFSET = 0.1034
# Franka's control-parameters documentation, radians.
JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
# Franka's "ready" pose: the hand points straight down, TCP about 0.48 m above the base.
HOME_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
FINGER_MAX = 0.04  # metres per finger, fully open

# Collision capsules per body: (body, from (3,), to (3,), radius), in the body's frame.
# from == to is a sphere. The names are the geoms' names, in this order.
ARM_CAPSULES = (
    ("link1", (0.0, 0.0, -0.19), (0.0, 0.0, 0.0), 0.065),
    ("link2", (0.0, 0.0, 0.0), (0.0, -0.22, 0.0), 0.06),
    ("link3", (0.0, 0.0, -0.10), (0.0825, 0.0, 0.0), 0.06),
    ("link4", (0.0, 0.0, 0.0), (-0.0825, 0.12, 0.0), 0.06),
    ("link5", (0.0, 0.0, -0.26), (0.0, 0.0, -0.02), 0.055),
    ("link6", (0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.05),
    ("link7", (0.0, 0.0, -0.02), (0.0, 0.0, 0.08), 0.045),
    ("hand", (0.0, -0.085, 0.035), (0.0, 0.085, 0.035), 0.03),
    ("left_finger", (0.0, 0.008, 0.012), (0.0, 0.008, 0.04), 0.01),
    ("right_finger", (0.0, -0.008, 0.012), (0.0, -0.008, 0.04), 0.01),
)


def _quat_rotx(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _geoms(body: str, contype: int, conaffinity: int, rgba: str) -> str:
    out = []
    for name, p0, p1, radius in ARM_CAPSULES:
        if name != body:
            continue
        if np.allclose(p0, p1):
            out.append(
                f'<geom name="{name}_col" type="sphere" pos="{_fmt(p0)}" size="{radius}" '
                f'contype="{contype}" conaffinity="{conaffinity}" rgba="{rgba}"/>'
            )
        else:
            out.append(
                f'<geom name="{name}_col" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" '
                f'size="{radius}" contype="{contype}" conaffinity="{conaffinity}" '
                f'rgba="{rgba}"/>'
            )
    return "\n".join(out)


def arm_mjcf(
    base_pos: tuple[float, float, float] = (-0.5, 0.0, 0.0),
    contype: int = 0,
    conaffinity: int = 0,
    armature: float = 5.0,
) -> str:
    """The arm as an MJCF <body> subtree (to paste into a <worldbody>).

    Args:
      base_pos: (3,) world position of the base (link0), metres.
      contype, conaffinity: collision bits of every arm geom (see `tabletop`).
      armature: joint armature, kg m^2 (large: the arm is position-driven kinematically).
    Returns:
      MJCF text with bodies link0..link7, hand, left_finger, right_finger; joints
      joint1..joint7, finger_left, finger_right; site "tcp" at the tool point.
    """
    white, grey = "0.92 0.92 0.95 1", "0.25 0.25 0.28 1"
    lines = [
        f'<body name="link0" pos="{_fmt(base_pos)}">',
        f'<geom name="link0_vis" type="cylinder" pos="0 0 0.07" size="0.09 0.07" '
        f'contype="0" conaffinity="0" rgba="{grey}" mass="4"/>',
    ]
    for i, ((a, d, alpha), (lo, hi)) in enumerate(zip(DH, JOINT_LIMITS, strict=True), 1):
        pos = (a, -d * math.sin(alpha), d * math.cos(alpha))
        lines.append(f'<body name="link{i}" pos="{_fmt(pos)}" quat="{_fmt(_quat_rotx(alpha))}">')
        lines.append(
            f'<joint name="joint{i}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
            f'armature="{armature}" damping="1"/>'
        )
        lines.append(_geoms(f"link{i}", contype, conaffinity, white if i % 2 else grey))
    # The hand: flange d = 0.107 along link7's z, rotated -pi/4 about it.
    c, s = math.cos(-math.pi / 8), math.sin(-math.pi / 8)
    lines.append(f'<body name="hand" pos="0 0 {FLANGE_D}" quat="{_fmt((c, 0, 0, s))}">')
    lines.append(_geoms("hand", contype, conaffinity, white))
    lines.append(f'<site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.006" rgba="1 0.2 0.2 1"/>')
    for side, sign in (("left", 1.0), ("right", -1.0)):
        lines.append(f'<body name="{side}_finger" pos="0 0 0.0584">')
        lines.append(
            f'<joint name="finger_{side}" type="slide" axis="0 {sign:g} 0" '
            f'range="0 {FINGER_MAX}" armature="{armature}" damping="1"/>'
        )
        lines.append(_geoms(f"{side}_finger", contype, conaffinity, grey))
        lines.append("</body>")
    lines.append("</body>")  # hand
    lines.extend("</body>" for _ in DH)
    lines.append("</body>")  # link0
    return "\n".join(lines)
