"""Writes the project's MJCF from the published numbers (shared docs: robot.md; see robot_models/README.md).

Run `python -m robot_models.generate` after changing a number here or in the object catalogue; a test checks
that the committed XML files are what this script writes. The robot XML stands alone; `scene_base.xml`
includes it; each task scene includes the base scene (MuJoCo Menagerie layout).

Actuator order (used everywhere, see maptca/sim/robot.py): left arm (6), left hand (16), right arm (6),
right hand (16). Hand order inside: index j0-j3, middle j0-j3, ring j0-j3, thumb j0-j3.
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent

# --- UR3 (CB3) standard DH: (a, d, alpha) per joint ------------------------------------------------------
UR3_DH = [(0.0, 0.1519, math.pi / 2), (-0.24365, 0.0, 0.0), (-0.21325, 0.0, 0.0),
          (0.0, 0.11235, math.pi / 2), (0.0, 0.08535, -math.pi / 2), (0.0, 0.0819, 0.0)]
UR3_MASS = [2.0, 3.42, 1.26, 0.8, 0.8, 0.35]
UR3_TORQUE = [56, 56, 28, 12, 12, 12]
UR3_KP = [2000, 2000, 1000, 500, 500, 500]
UR3_DAMPING = [20, 20, 10, 4, 4, 4]
UR3_ARMATURE = [0.1, 0.1, 0.05, 0.02, 0.02, 0.02]
UR3_LINK_RADIUS = [0.045, 0.04, 0.035, 0.03, 0.03, 0.03]
UR3_JOINT_NAMES = ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"]
# +-360 deg for all joints except the elbow, which is physically limited to about +-180 deg.
UR3_RANGE = [2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi]

# --- Allegro (V3-like) hand, right-hand palm frame: fingers along +z, palm face toward -x ----------------
PALM_OFFSET = 0.095            # finger-base plane from the wrist flange
PALM_HALF = (0.02, 0.055, 0.0475)
FINGER_BASES = {"ff": 0.0435, "mf": 0.0, "rf": -0.0435}   # y of index / middle / ring
FINGER_SPLAY = {"ff": math.radians(5), "mf": 0.0, "rf": math.radians(-5)}
FINGER_LEN = [0.0164, 0.054, 0.0384, 0.0267]               # j0->j1, j1->j2, j2->j3, j3->tip
FINGER_RANGE = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
THUMB_BASE = (-0.018, 0.019, -0.046)
THUMB_RANGE = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]
THUMB_KP, THUMB_FORCE = 10, 1.5   # tunables, like the finger numbers (see robot_models/README.md)
FINGER_RADIUS = 0.0115
TIP_RADIUS = 0.012
HAND_MASS = 0.97
PALM_MASS = 0.4

SIDES = {"left": +0.28, "right": -0.28}   # base y; the robot faces +x across the table
BASE_X, TABLE_TOP, RISER = -0.16, 0.70, 0.10
# Collision bits: 1 static fixtures, 2 task objects, 4 left robot, 8 right robot. Each robot side collides with
# fixtures, objects and the other side, never with itself (intra-arm links overlap at the joints by design).
COLLISION = {"left": (4, 1 | 2 | 8), "right": (8, 1 | 2 | 4)}


def _mirror(side: str, v):
    """Left hand = mirror of the right through the palm x-z plane; axes are pseudo-vectors."""
    return v if side == "right" else (v[0], -v[1], v[2])


def _mirror_axis(side: str, a):
    return a if side == "right" else (-a[0], a[1], -a[2])


def _f(*v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _quat_x(angle: float):
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _finger_xml(side: str, name: str, indent: str) -> str:
    p = f"{side}_{name}"
    y = FINGER_BASES[name]
    splay = FINGER_SPLAY[name] * (1 if side == "right" else -1)
    L = FINGER_LEN
    mass = (HAND_MASS - PALM_MASS) / 4 / 4
    out = [f'{indent}<body name="{p}_base" pos="{_f(*_mirror(side, (0, y, 0)))}" quat="{_f(*_quat_x(splay))}">']
    # j0 abducts about the palm normal; j1..j3 flex toward the palm face (-x)
    axes = [_mirror_axis(side, (1, 0, 0))] + [_mirror_axis(side, (0, -1, 0))] * 3
    lengths = FINGER_LEN
    depth = indent
    for j in range(4):
        depth += "  "
        pos = (0, 0, 0) if j == 0 else (0, 0, lengths[j - 1])
        out.append(f'{depth}<body name="{p}_link{j}" pos="{_f(*pos)}">')
        out.append(f'{depth}  <inertial pos="0 0 {lengths[j] / 2:.4g}" mass="{mass:.4g}" diaginertia="1e-5 1e-5 1e-5"/>')
        lo, hi = FINGER_RANGE[j]
        out.append(f'{depth}  <joint name="{p}_j{j}" class="allegro" axis="{_f(*axes[j])}" range="{lo} {hi}"/>')
        if lengths[j] > 0.02:
            out.append(f'{depth}  <geom name="{p}_g{j}" class="{side}_col" type="capsule" size="{FINGER_RADIUS}" '
                       f'fromto="0 0 0 0 0 {lengths[j]:.4g}" material="allegro_black"/>')
        if j == 3:
            out.append(f'{depth}  <geom name="{p}_tip" class="{side}_col" type="sphere" size="{TIP_RADIUS}" '
                       f'pos="0 0 {lengths[3]:.4g}" material="allegro_white"/>')
            out.append(f'{depth}  <site name="{p}_tip" pos="0 0 {lengths[3]:.4g}" size="0.004"/>')
    for j in range(4):
        out.append(f'{indent}{"  " * (4 - j)}</body>')
    out.append(f"{indent}</body>")
    return "\n".join(out)


def _thumb_xml(side: str, indent: str) -> str:
    p = f"{side}_th"
    mass = (HAND_MASS - PALM_MASS) / 4 / 4
    # The thumb root lies along +y in the palm plane; j0 swings it about the hand axis (+z) into opposition in
    # front of the palm face, j1 twists it about its own axis, j2/j3 curl it toward the fingers (+z).
    axes = [_mirror_axis(side, (0, 0, 1)), _mirror_axis(side, (0, 1, 0)),
            _mirror_axis(side, (1, 0, 0)), _mirror_axis(side, (1, 0, 0))]
    out = [f'{indent}<body name="{p}_base" pos="{_f(*_mirror(side, THUMB_BASE))}">']
    depth = indent
    tip_len = 0.0423
    seg = [0.0, 0.0177, 0.0514, tip_len]   # length of link j (from its joint to the next joint / tip)
    offs = [0.0, 0.0, 0.0177, 0.0514]       # offset of joint j from joint j-1
    for j in range(4):
        depth += "  "
        pos = _mirror(side, (0, offs[j], 0))
        out.append(f'{depth}<body name="{p}_link{j}" pos="{_f(*pos)}">')
        out.append(f'{depth}  <inertial pos="{_f(*_mirror(side, (0, seg[j] / 2, 0)))}" mass="{mass:.4g}" diaginertia="1e-5 1e-5 1e-5"/>')
        lo, hi = THUMB_RANGE[j]
        out.append(f'{depth}  <joint name="{p}_j{j}" class="allegro" axis="{_f(*axes[j])}" range="{lo} {hi}"/>')
        if seg[j] > 0.03:
            end = _mirror(side, (0, seg[j], 0))
            out.append(f'{depth}  <geom name="{p}_g{j}" class="{side}_col" type="capsule" size="{FINGER_RADIUS}" '
                       f'fromto="0 0 0 {_f(*end)}" material="allegro_black"/>')
        if j == 3:
            tip = _mirror(side, (0, tip_len, 0))
            out.append(f'{depth}  <geom name="{p}_tip" class="{side}_col" type="sphere" size="{TIP_RADIUS}" '
                       f'pos="{_f(*tip)}" material="allegro_white"/>')
            out.append(f'{depth}  <site name="{p}_tip" pos="{_f(*tip)}" size="0.004"/>')
    for j in range(4):
        out.append(f'{indent}{"  " * (4 - j)}</body>')
    out.append(f"{indent}</body>")
    return "\n".join(out)


def _hand_xml(side: str, indent: str) -> str:
    i2 = indent + "  "
    grasp = _mirror(side, (-0.058, 0.0, 0.012))
    lines = [
        f'{indent}<body name="{side}_palm" pos="0 0 {PALM_OFFSET}">',
        f'{i2}<inertial pos="0 0 {-PALM_HALF[2]:.4g}" mass="{PALM_MASS}" diaginertia="6e-4 5e-4 3e-4"/>',
        f'{i2}<geom name="{side}_palm" class="{side}_col" type="box" size="{_f(*PALM_HALF)}" '
        f'pos="0 0 {-PALM_HALF[2]:.4g}" material="allegro_black"/>',
        f'{i2}<site name="{side}_palm_center" pos="{-PALM_HALF[0]:.4g} 0 {-PALM_HALF[2]:.4g}" size="0.005"/>',
        # Where the centre of a power-grasped object sits: below the palm face, between thumb and fingers.
        f'{i2}<site name="{side}_grasp" pos="{_f(*grasp)}" size="0.008" rgba="0 1 0 0.3"/>',
    ]
    for name in FINGER_BASES:
        lines.append(_finger_xml(side, name, i2))
    lines.append(_thumb_xml(side, i2))
    lines.append(f"{indent}</body>")
    return "\n".join(lines)


def _arm_xml(side: str) -> str:
    y = SIDES[side]
    ind = "    "
    out = [f'    <body name="{side}_base" pos="{BASE_X} {y} {TABLE_TOP + RISER}" quat="0 0 0 1">',
           f'      <geom name="{side}_pedestal" class="pedestal" type="cylinder" size="0.06 {RISER / 2}" pos="0 0 {-RISER / 2}"/>',
           f'      <geom class="visual" type="cylinder" size="0.05 0.03" pos="0 0 0.03" material="ur_grey"/>']
    depth = "      "
    pos = (0, 0, 0)
    quat = (1, 0, 0, 0)
    for i, (a, d, alpha) in enumerate(UR3_DH):
        name = f"{side}_{UR3_JOINT_NAMES[i]}"
        out.append(f'{depth}<body name="{side}_link{i + 1}" pos="{_f(*pos)}" quat="{_f(*quat)}">')
        d2 = depth + "  "
        com = (a / 2, 0, d / 2)
        out.append(f'{d2}<inertial pos="{_f(*com)}" mass="{UR3_MASS[i]}" diaginertia="{_f(*([UR3_MASS[i] * 0.004] * 3))}"/>')
        cls = "ur3_large" if i < 2 else ("ur3_medium" if i == 2 else "ur3_small")
        r = UR3_RANGE[i]
        out.append(f'{d2}<joint name="{name}" class="{cls}" range="{-r:.6g} {r:.6g}"/>')
        if abs(a) > 1e-9 or abs(d) > 1e-9:
            out.append(f'{d2}<geom name="{side}_link{i + 1}" class="{side}_col" type="capsule" size="{UR3_LINK_RADIUS[i]}" '
                       f'fromto="0 0 0 {_f(a, 0, d)}" material="{"ur_blue" if i in (1, 2) else "ur_grey"}"/>')
        pos, quat = (a, 0, d), _quat_x(alpha)
        depth = d2
    out.append(f'{depth}<site name="{side}_flange" pos="0 0 0" size="0.005"/>')
    # the hand mounts on the flange: (0, 0, d6) in link 6
    out.append(f'{depth}<body name="{side}_hand" pos="0 0 {UR3_DH[5][1]}">')
    out.append(_hand_xml(side, depth + "  "))
    out.append(f"{depth}</body>")
    for i in range(6):
        out.append(f'{"      " + "  " * (5 - i)}</body>')
    out.append("    </body>")
    return "\n".join(out)


def _actuators() -> str:
    lines = []
    for side in ("left", "right"):
        for i, j in enumerate(UR3_JOINT_NAMES):
            cls = "ur3_large" if i < 2 else ("ur3_medium" if i == 2 else "ur3_small")
            r = UR3_RANGE[i]
            lines.append(f'    <position name="{side}_{j}" joint="{side}_{j}" class="{cls}" ctrlrange="{-r:.6g} {r:.6g}"/>')
        for f in ("ff", "mf", "rf"):
            for j in range(4):
                lo, hi = FINGER_RANGE[j]
                lines.append(f'    <position name="{side}_{f}_j{j}" joint="{side}_{f}_j{j}" class="allegro" ctrlrange="{lo} {hi}"/>')
        for j in range(4):
            lo, hi = THUMB_RANGE[j]
            lines.append(f'    <position name="{side}_th_j{j}" joint="{side}_th_j{j}" class="allegro_thumb" ctrlrange="{lo} {hi}"/>')
    return "\n".join(lines)


def _gravcomp(xml: str) -> str:
    """gravcomp is per body: it stands in for the arm controllers' gravity compensation."""
    return xml.replace("<body name=", '<body gravcomp="1" name=')


def robot_xml() -> str:
    lt, la = COLLISION["left"]
    rt, ra = COLLISION["right"]
    large = f'kp="{UR3_KP[0]}" forcerange="-{UR3_TORQUE[0]} {UR3_TORQUE[0]}"'
    return f"""<!-- Bimanual UR3 + Allegro-like hands, 44 actuated DoF. Generated by robot_models/generate.py: edit that. -->
<mujoco model="ur3_allegro_bimanual">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="ur3_allegro">
      <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1.2 0.02 0.002" condim="4"/>
      <default class="ur3_large">
        <joint axis="0 0 1" damping="{UR3_DAMPING[0]}" armature="{UR3_ARMATURE[0]}"/>
        <position {large}/>
      </default>
      <default class="ur3_medium">
        <joint axis="0 0 1" damping="{UR3_DAMPING[2]}" armature="{UR3_ARMATURE[2]}"/>
        <position kp="{UR3_KP[2]}" forcerange="-{UR3_TORQUE[2]} {UR3_TORQUE[2]}"/>
      </default>
      <default class="ur3_small">
        <joint axis="0 0 1" damping="{UR3_DAMPING[3]}" armature="{UR3_ARMATURE[3]}"/>
        <position kp="{UR3_KP[3]}" forcerange="-{UR3_TORQUE[3]} {UR3_TORQUE[3]}"/>
      </default>
      <default class="allegro">
        <joint damping="0.1" armature="0.002"/>
        <position kp="3" forcerange="-0.7 0.7"/>
        <!-- the thumb is the wall the three fingers pull an object against: stiffer than a finger -->
        <default class="allegro_thumb"><position kp="{THUMB_KP}" forcerange="-{THUMB_FORCE} {THUMB_FORCE}"/></default>
      </default>
      <default class="left_col"><geom contype="{lt}" conaffinity="{la}"/></default>
      <default class="right_col"><geom contype="{rt}" conaffinity="{ra}"/></default>
      <default class="pedestal"><geom contype="1" conaffinity="{2 | 4 | 8}" rgba="0.3 0.3 0.32 1"/></default>
      <default class="visual"><geom contype="0" conaffinity="0" group="2"/></default>
    </default>
  </default>
  <asset>
    <material name="ur_grey" rgba="0.75 0.75 0.78 1"/>
    <material name="ur_blue" rgba="0.35 0.55 0.8 1"/>
    <material name="allegro_black" rgba="0.15 0.15 0.15 1"/>
    <material name="allegro_white" rgba="0.92 0.92 0.92 1"/>
  </asset>
  <worldbody>
    <body name="robot" childclass="ur3_allegro">
{_gravcomp(_arm_xml("left"))}
{_gravcomp(_arm_xml("right"))}
    </body>
  </worldbody>
  <contact>
    <!-- the bases are welded to the world, so MuJoCo's parent-child filter does not cover the shoulder -->
    <exclude body1="left_base" body2="left_link1"/>
    <exclude body1="right_base" body2="right_link1"/>
  </contact>
  <actuator>
{_actuators()}
  </actuator>
</mujoco>
"""


# --- scenes ----------------------------------------------------------------------------------------------
def base_scene_xml() -> str:
    tx, ty, th = 0.42, 0.62, TABLE_TOP / 2
    return f"""<!-- Base scene: table, mounts, lights, cameras; includes the robot. Generated by robot_models/generate.py. -->
<mujoco model="maptca_base_scene">
  <include file="ur3_allegro_bimanual.xml"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <size memory="20M"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <default class="fixture">
      <geom contype="1" conaffinity="{2 | 4 | 8}" friction="0.8 0.02 0.002" condim="3" solref="0.004 1"/>
    </default>
    <default class="object">
      <geom contype="2" conaffinity="{1 | 2 | 4 | 8}" friction="1.2 0.02 0.002" condim="6" solref="0.004 1"
            solimp="0.95 0.99 0.001"/>
    </default>
    <default class="zone"><geom contype="0" conaffinity="0" type="cylinder" group="1"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.3" rgb2="0.3 0.32 0.35" width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="table" rgba="0.55 0.42 0.3 1"/>
    <material name="wood" rgba="0.7 0.55 0.38 1"/>
    <material name="ceramic" rgba="0.93 0.93 0.9 1"/>
    <material name="steel" rgba="0.7 0.72 0.75 1"/>
  </asset>
  <worldbody>
    <light pos="0.2 0 2.2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="{2 | 4 | 8}"/>
    <body name="table" pos="0.22 0 {th}">
      <geom name="table_top" class="fixture" type="box" size="{tx} {ty} {th}" material="table"/>
    </body>
    <site name="table_surface" pos="0.22 0 {TABLE_TOP}" size="0.01"/>
    <camera name="front" pos="1.25 0 1.45" xyaxes="0 1 0 -0.55 0 0.84" fovy="50"/>
    <camera name="top" pos="0.15 0 1.9" xyaxes="0 1 0 -1 0 0" fovy="55"/>
  </worldbody>
</mujoco>
"""


def _object_body(slot: str, obj_name: str, pos: tuple[float, float]) -> str:
    from maptca.sim.objects import get_object

    o = get_object(obj_name)
    z = TABLE_TOP + o.half_height + 0.001
    return (f'    <body name="{slot}" pos="{pos[0]} {pos[1]} {z:.4f}">\n'
            f'      <freejoint name="{slot}_free"/>\n'
            f'      <geom name="{slot}_geom" class="object" type="{o.shape}" size="{_f(*o.size)}" mass="{o.mass}" '
            f'rgba="{_f(*o.rgba)}"/>\n'
            f'    </body>')


def _ring(name: str, center, radius: float, wall_h: float, n: int, thick: float, cls: str, mat: str,
          z0: float = 0.0) -> str:
    """A round container wall approximated by n thin boxes (convex pieces keep collisions exact and cheap)."""
    seg = 2 * radius * math.tan(math.pi / n) / 2 + 0.002
    out = []
    for k in range(n):
        th = 2 * math.pi * k / n
        x, y = radius * math.cos(th), radius * math.sin(th)
        q = (math.cos(th / 2), 0, 0, math.sin(th / 2))
        out.append(f'      <geom name="{name}_wall{k}" class="{cls}" type="box" size="{thick} {seg:.4f} {wall_h / 2}" '
                   f'pos="{center[0] + x:.4f} {center[1] + y:.4f} {z0 + wall_h / 2:.4f}" quat="{_f(*q)}" material="{mat}"/>')
    return "\n".join(out)


TASK_DEFAULT_OBJECTS = {"lh1": ("apple", "orange"), "lh2": ("box", "soap"), "lh3": (), "lh3_mirror": (),
                        "lh4": ("peach", "pear")}
OBJECT_START = {"lh1": ((0.22, 0.25), (0.22, -0.25)), "lh2": ((0.22, 0.30), (0.22, -0.30)),
                "lh4": ((0.24, 0.30), (0.24, -0.30))}

# Fixture layout. The UR3 reaches table level palm-down in a band 0.33-0.55 m from its base (see
# robot_models/README.md), so every pick and place location lies in that band of the arm that uses it.
BOWL = dict(pos=(0.25, 0.0), radius=0.085, wall=0.045)
CABINET = dict(pos=(0.45, 0.0), half=(0.1, 0.16), height=0.16, drawer_depth=0.17, drawer_wall=0.06, travel=0.22)
KETTLE = dict(pos=(0.24, -0.22), radius=0.05, half_h=0.055)
CUP = dict(pos=(0.22, 0.2), radius=0.032, half_h=0.042)
PERSON = dict(pos=(0.34, 0.34), radius=0.07)
PERSON_MIRRORED = (0.31, -0.31)
TRAY = dict(pos=(0.23, 0.0), half=(0.085, 0.12), rim=0.022)
SERVE = dict(pos=(0.35, 0.0), radius=0.06)


def _lh1() -> str:
    bx, by = BOWL["pos"]
    return f"""    <body name="bowl" pos="{bx} {by} {TABLE_TOP}">
      <geom name="bowl_bottom" class="fixture" type="cylinder" size="{BOWL['radius']} 0.004" pos="0 0 0.004" material="ceramic"/>
{_ring("bowl", (0, 0), BOWL['radius'], BOWL['wall'], 10, 0.004, "fixture", "ceramic")}
      <site name="bowl_target" pos="0 0 0.03" size="0.01"/>
    </body>"""


def _lh2() -> str:
    c = CABINET
    cx, cy = c["pos"]
    hx, hy = c["half"]
    h = c["height"]
    t = 0.008
    dd = c["drawer_depth"]
    dw = c["drawer_wall"]
    dhy = hy - t - 0.004
    # Drawer body origin = centre of its floor with the drawer closed; the slide joint opens it toward the
    # robot (-x). qpos 0 is closed; the task starts it open.
    return f"""    <body name="cabinet" pos="{cx} {cy} {TABLE_TOP}">
      <geom name="cabinet_top" class="fixture" type="box" size="{hx} {hy} {t}" pos="0 0 {h - t}" material="wood"/>
      <geom name="cabinet_left" class="fixture" type="box" size="{hx} {t} {h / 2}" pos="0 {hy - t} {h / 2}" material="wood"/>
      <geom name="cabinet_right" class="fixture" type="box" size="{hx} {t} {h / 2}" pos="0 {-hy + t} {h / 2}" material="wood"/>
      <geom name="cabinet_back" class="fixture" type="box" size="{t} {hy} {h / 2}" pos="{hx - t} 0 {h / 2}" material="wood"/>
      <body name="drawer" pos="{-hx + dd / 2 + t} 0 0.006">
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {c['travel']}" damping="5" frictionloss="2"/>
        <geom name="drawer_floor" class="fixture" type="box" size="{dd / 2} {dhy:.4f} 0.004" pos="0 0 0.004" mass="0.4" material="wood"/>
        <geom name="drawer_front" class="fixture" type="box" size="{t} {hy - 0.004:.4f} {h / 2 - 0.012:.4f}" pos="{-dd / 2 - t} 0 {h / 2 - 0.012:.4f}" mass="0.2" material="wood"/>
        <geom name="drawer_back" class="fixture" type="box" size="0.004 {dhy:.4f} {dw / 2}" pos="{dd / 2 - 0.004} 0 {dw / 2}" mass="0.05" material="wood"/>
        <geom name="drawer_left" class="fixture" type="box" size="{dd / 2} 0.004 {dw / 2}" pos="0 {dhy - 0.004:.4f} {dw / 2}" mass="0.05" material="wood"/>
        <geom name="drawer_right" class="fixture" type="box" size="{dd / 2} 0.004 {dw / 2}" pos="0 {-dhy + 0.004:.4f} {dw / 2}" mass="0.05" material="wood"/>
        <geom name="drawer_handle" class="fixture" type="capsule" size="0.008" fromto="{-dd / 2 - 2 * t - 0.03} -0.06 {h / 2} {-dd / 2 - 2 * t - 0.03} 0.06 {h / 2}" mass="0.05" material="steel"/>
        <geom class="fixture" type="box" size="0.015 0.005 0.006" pos="{-dd / 2 - 2 * t - 0.015} -0.055 {h / 2}" mass="0.01" material="steel"/>
        <geom class="fixture" type="box" size="0.015 0.005 0.006" pos="{-dd / 2 - 2 * t - 0.015} 0.055 {h / 2}" mass="0.01" material="steel"/>
        <site name="drawer_inside" pos="0 0 0.02" size="0.01"/>
        <site name="drawer_handle" pos="{-dd / 2 - 2 * t - 0.03} 0 {h / 2}" size="0.006"/>
      </body>
    </body>"""


POUR_SPOT = (0.24, 0.04)   # where the cup is held while the kettle pours (the mirrored scene: y negated)


def _lh3(mirror: bool = False) -> str:
    """LH#3: the kettle on the right arm's side, the cup on the left's. `mirror` swaps the sides (every y
    negated, spout and handles included), so that the left arm pours: the DPA needs tilts by either hand."""
    k, cu, p = KETTLE, CUP, PERSON
    r, hh = k["radius"], k["half_h"]
    s = -1 if mirror else 1
    # the two UR3s are the same arm turned about, not mirror images: the right one drags the cup less far toward
    # its outer side at table height, so the mirrored person zone sits 4 cm nearer its base
    pz = PERSON_MIRRORED if mirror else p["pos"]
    # The cup has a flat stick handle toward +y (the left arm holds it there, leaving the mouth free for the
    # pour; flat so that the grip resists the cup's weight turning it about the handle).
    # The kettle's handle spans the top along y, the spout points +y (toward the cup side): rolling the hand about
    # its own axis (wrist 3) tilts the spout down.
    return f"""    <body name="kettle" pos="{k['pos'][0]} {s * k['pos'][1]} {TABLE_TOP + hh + 0.001}">
      <freejoint name="kettle_free"/>
      <geom name="kettle_body" class="object" type="cylinder" size="{r} {hh}" mass="0.35" material="steel"/>
      <geom name="kettle_spout" class="object" type="capsule" size="0.009" fromto="0 {s * (r - 0.01):g} 0.0 0 {s * (r + 0.06):g} {hh + 0.02}" mass="0.02" material="steel"/>
      <geom name="kettle_post_a" class="object" type="capsule" size="0.007" fromto="0 -0.035 {hh} 0 -0.035 {hh + 0.05}" mass="0.01" rgba="0.1 0.1 0.1 1"/>
      <geom name="kettle_post_b" class="object" type="capsule" size="0.007" fromto="0 0.035 {hh} 0 0.035 {hh + 0.05}" mass="0.01" rgba="0.1 0.1 0.1 1"/>
      <geom name="kettle_handle" class="object" type="capsule" size="0.011" fromto="0 -0.04 {hh + 0.055} 0 0.04 {hh + 0.055}" mass="0.02" rgba="0.1 0.1 0.1 1"/>
      <site name="kettle_handle" pos="0 0 {hh + 0.055}" size="0.006"/>
      <site name="kettle_spout_tip" pos="0 {s * (r + 0.06):g} {hh + 0.02}" size="0.006"/>
    </body>
    <body name="cup" pos="{cu['pos'][0]} {s * cu['pos'][1]} {TABLE_TOP + cu['half_h'] + 0.001}">
      <freejoint name="cup_free"/>
      <geom name="cup_geom" class="object" type="cylinder" size="{cu['radius']} {cu['half_h']}" mass="0.25" material="ceramic"/>
      <geom name="cup_handle" class="object" type="box" size="0.007 0.04 0.016" pos="0 {s * (cu['radius'] + 0.036):g} {cu['half_h'] - 0.017}" mass="0.01" material="ceramic"/>
      <site name="cup_mouth" pos="0 0 {cu['half_h']}" size="0.006"/>
      <site name="cup_handle" pos="0 {s * (cu['radius'] + 0.055):g} {cu['half_h'] - 0.017}" size="0.006"/>
    </body>
    <body name="person_zone" pos="{pz[0]} {pz[1]} {TABLE_TOP + 0.0005}">
      <geom name="person_zone" class="zone" size="{p['radius']} 0.0005" rgba="0.2 0.8 0.3 0.5"/>
    </body>
    <site name="pour_spot" pos="{POUR_SPOT[0]} {s * POUR_SPOT[1]} {TABLE_TOP}" size="0.005" rgba="0 0 0 0"/>"""


def _lh4() -> str:
    t, s = TRAY, SERVE
    hx, hy = t["half"]
    rim = t["rim"]
    return f"""    <body name="tray" pos="{t['pos'][0]} {t['pos'][1]} {TABLE_TOP + 0.005}">
      <freejoint name="tray_free"/>
      <geom name="tray_base" class="object" type="box" size="{hx} {hy} 0.004" mass="0.25" friction="0.35 0.01 0.001" material="steel"/>
      <geom name="tray_rim_back" class="object" type="box" size="0.004 {hy} {rim / 2}" pos="{-hx} 0 {rim / 2}" mass="0.02" material="steel"/>
      <geom name="tray_rim_front" class="object" type="box" size="0.004 {hy} {rim / 2}" pos="{hx} 0 {rim / 2}" mass="0.02" material="steel"/>
      <geom name="tray_rim_left" class="object" type="box" size="{hx} 0.004 {rim / 2}" pos="0 {hy} {rim / 2}" mass="0.02" material="steel"/>
      <geom name="tray_rim_right" class="object" type="box" size="{hx} 0.004 {rim / 2}" pos="0 {-hy} {rim / 2}" mass="0.02" material="steel"/>
    </body>
    <body name="serve_zone" pos="{s['pos'][0]} {s['pos'][1]} {TABLE_TOP + 0.0005}">
      <geom name="serve_zone" class="zone" size="{s['radius']} 0.0005" rgba="0.9 0.8 0.2 0.5"/>
    </body>"""


TASK_TITLES = {"lh1": "Relocate two objects in the bowl.",
               "lh2": "Pick up two objects, relocate them into the drawer, and then push the drawer door.",
               "lh3": "Pick up a kettle and a cup, pour water into the cup, and push it to the person.",
               "lh3_mirror": "Pick up a kettle and a cup, pour water into the cup, and push it to the person.",
               "lh4": "Relocate two objects in the tray, and push serve."}
FIXTURES = {"lh1": _lh1, "lh2": _lh2, "lh3": _lh3, "lh3_mirror": lambda: _lh3(mirror=True), "lh4": _lh4}


def task_scene_xml(task: str) -> str:
    bodies = [FIXTURES[task]()]
    for slot, obj, pos in zip(("obj_a", "obj_b"), TASK_DEFAULT_OBJECTS[task], OBJECT_START.get(task, ())):
        bodies.append(_object_body(slot, obj, pos))
    body = "\n".join(bodies)
    return f"""<!-- {task.upper()}: "{TASK_TITLES[task]}" Generated by robot_models/generate.py. -->
<mujoco model="maptca_{task}">
  <include file="scene_base.xml"/>
  <worldbody>
{body}
  </worldbody>
</mujoco>
"""


def all_files() -> dict[str, str]:
    files = {"ur3_allegro_bimanual.xml": robot_xml(), "scene_base.xml": base_scene_xml()}
    for task in FIXTURES:
        files[f"{task}.xml"] = task_scene_xml(task)
    return files


def main() -> None:
    for name, text in all_files().items():
        (HERE / name).write_text(text)
        print("wrote", HERE / name)


if __name__ == "__main__":
    main()
