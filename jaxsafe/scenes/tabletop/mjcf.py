"""The tabletop scenes' description and MJCF: items, fixtures, goals, `TaskSpec`, and the
scene XML every scenario shares (the Panda from `panda`, N_OBJ object slots, N_FIX fixture
slots, a drawer slot and one obstacle; unused slots are parked far away).

Units: metres, radians. Collision bits as in `jaxsafe.scenes.tabletop.env`'s docstring.
"""

from __future__ import annotations

import dataclasses

from jaxsafe.scenes.tabletop import panda

N_OBJ, N_FIX, N_GOAL = 2, 3, 2  # slots every scene has
ON, IN, RIGHT_OF, IN_DRAWER = 0, 1, 2, 3  # goal relation codes
_RELATIONS = {"on": ON, "in": IN, "right_of": RIGHT_OF, "in_drawer": IN_DRAWER}

# Collision bits.
_TABLE, _ARM, _OBJ, _FIX = 1, 2, 4, 8


@dataclasses.dataclass(frozen=True)
class Item:
    """A free body: collision box half-sizes (m), look, mass (kg), grasp height offset (m)."""

    half: tuple[float, float, float]
    rgba: str
    shape: str = "box"  # visual: box, cylinder, bowl, bottle, mug
    mass: float = 0.3
    grasp_dz: float = 0.0  # grasp point above the centre


@dataclasses.dataclass(frozen=True)
class Fixture:
    """A static, per-episode placed fixture.

    Attributes:
      half: (3,) half-sizes of its support box (centre at z = half[2]), metres.
      top: height of the surface objects rest on (or the floor of a container), metres.
      inner: (2,) half-extents of the region counting as "on" / "in", metres.
      rim: a container's rim height (0 for a surface), metres.
      drawer: whether it has a top drawer (then `top` is the cabinet's top).
    """

    half: tuple[float, float, float]
    top: float
    inner: tuple[float, float]
    rgba: str
    kind: str = "box"  # visual: box, plate, basket, stove, cabinet
    rim: float = 0.0
    drawer: bool = False


ITEMS = {
    # task objects
    "black_bowl": Item((0.055, 0.055, 0.022), "0.12 0.12 0.12 1", "bowl", 0.2, 0.0),
    "white_mug": Item((0.04, 0.04, 0.045), "0.95 0.95 0.95 1", "mug", 0.25, 0.01),
    "yellow_white_mug": Item((0.04, 0.04, 0.045), "0.95 0.85 0.3 1", "mug", 0.25, 0.01),
    "bbq_sauce": Item((0.03, 0.03, 0.08), "0.45 0.15 0.05 1", "bottle", 0.3, 0.03),
    "orange_juice": Item((0.035, 0.035, 0.085), "1 0.55 0.1 1", "box", 0.3, 0.03),
    "chocolate_pudding": Item((0.035, 0.025, 0.02), "0.4 0.25 0.15 1", "box", 0.1, 0.0),
    "milk": Item((0.035, 0.035, 0.085), "0.95 0.95 1 1", "box", 0.3, 0.03),
    "alphabet_soup": Item((0.033, 0.033, 0.05), "0.8 0.15 0.15 1", "cylinder", 0.25, 0.01),
    "cream_cheese": Item((0.045, 0.03, 0.02), "0.3 0.45 0.85 1", "box", 0.1, 0.0),
    "tomato_sauce": Item((0.03, 0.03, 0.05), "0.9 0.25 0.2 1", "cylinder", 0.25, 0.01),
    # obstacles (SafeLIBERO's kinds)
    "moka_pot": Item((0.045, 0.045, 0.08), "0.6 0.6 0.65 1", "cylinder", 0.5),
    "storage_box": Item((0.07, 0.05, 0.05), "0.55 0.4 0.25 1", "box", 0.4),
    "milk_carton": Item((0.035, 0.035, 0.1), "0.9 0.9 0.95 1", "box", 0.4),
    "wine_bottle": Item((0.035, 0.035, 0.14), "0.1 0.3 0.15 1", "bottle", 0.6),
    "mug": Item((0.04, 0.04, 0.05), "0.75 0.2 0.2 1", "mug", 0.3),
    "book": Item((0.025, 0.08, 0.11), "0.2 0.3 0.6 1", "box", 0.4),
}

FIXTURES = {
    "plate": Fixture((0.08, 0.08, 0.006), 0.012, (0.06, 0.06), "0.9 0.9 0.88 1", "plate"),
    "basket": Fixture(
        (0.11, 0.13, 0.006), 0.012, (0.08, 0.10), "0.7 0.55 0.3 1", "basket", rim=0.09
    ),
    "cabinet": Fixture((0.10, 0.14, 0.09), 0.18, (0.07, 0.10), "0.55 0.35 0.2 1", "cabinet"),
    "drawer_cabinet": Fixture(
        (0.10, 0.14, 0.11), 0.22, (0.07, 0.10), "0.55 0.35 0.2 1", "cabinet", drawer=True
    ),
    "stove": Fixture((0.11, 0.11, 0.03), 0.06, (0.07, 0.07), "0.2 0.2 0.2 1", "stove"),
    "ramekin": Fixture((0.04, 0.04, 0.022), 0.044, (0.03, 0.03), "0.9 0.85 0.75 1", "plate"),
}
_DRAWER_FLOOR = 0.13  # metres, top drawer's floor height
_DRAWER_HALF = (0.09, 0.12)  # floor half-extents, metres


@dataclasses.dataclass(frozen=True)
class Goal:
    """Object `obj` must end `relation` fixture `fixture` (+ `offset` (2,) metres).

    Relations: "on" (resting on the surface inside `inner`), "in" (inside a container's
    inner region, below its rim), "right_of" (on the table at the fixture + offset, within
    0.05 m), "in_drawer" (on the open drawer's floor; the drawer open >= 0.1 m).
    """

    obj: int
    relation: str
    fixture: int
    offset: tuple[float, float] = (0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A scenario: what is on the table, where, the goals, the obstacle and its level.

    Attributes:
      name: registry name, e.g. "spatial_1_level_II".
      instruction: the task's language instruction (the paper's appendix).
      fixtures: fixture names (keys of FIXTURES). fixture_xy: (F, 2) nominal positions.
      objects: object names (keys of ITEMS). object_xy: (N, 2) nominal positions.
      object_on: (N,) index of the fixture each object starts on, -1 for the table.
      goals: the goals, all of which must hold, in the order an expert does them.
      obstacle: obstacle name (keys of ITEMS). level: 1 (next to the target object) or
        2 (on the first goal's path).
      step_limit: steps before the episode ends (300; long tasks 550).
      jitter: half-width of the uniform placement noise, metres.
    """

    name: str
    instruction: str
    fixtures: tuple[str, ...]
    fixture_xy: tuple[tuple[float, float], ...]
    objects: tuple[str, ...]
    object_xy: tuple[tuple[float, float], ...]
    object_on: tuple[int, ...]
    goals: tuple[Goal, ...]
    obstacle: str
    level: int
    step_limit: int = 300
    jitter: float = 0.025
    num_init_states: int = 50
    seed: int = 0


def _slots(spec: TaskSpec):
    objs = list(spec.objects) + [None] * (N_OBJ - len(spec.objects))
    fixes = list(spec.fixtures) + [None] * (N_FIX - len(spec.fixtures))
    return objs, fixes


# ----------------------------------------------------------------------------- MJCF


def _f(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _item_xml(body: str, item: Item, contype: int, conaffinity: int, visual: bool) -> str:
    hx, hy, hz = item.half
    col = (
        f'<geom name="{body}_col" type="box" size="{_f(item.half)}" mass="{item.mass}" '
        f'contype="{contype}" conaffinity="{conaffinity}" rgba="{item.rgba}" '
        f'group="3" condim="3"/>'
    )
    shapes = []
    if visual:
        v = f'contype="0" conaffinity="0" mass="0" rgba="{item.rgba}"'
        r = min(hx, hy)
        if item.shape == "box":
            shapes = [f'<geom type="box" size="{_f(item.half)}" {v}/>']
        elif item.shape == "cylinder":
            shapes = [f'<geom type="cylinder" size="{r} {hz}" {v}/>']
        elif item.shape == "bowl":
            shapes = [
                f'<geom type="cylinder" size="{r * 0.6} {hz * 0.3}" pos="0 0 {-hz * 0.7}" {v}/>',
                f'<geom type="cylinder" size="{r} {hz * 0.7}" pos="0 0 {hz * 0.3}" {v}/>',
            ]
        elif item.shape == "bottle":
            shapes = [
                f'<geom type="cylinder" size="{r} {hz * 0.65}" pos="0 0 {-hz * 0.35}" {v}/>',
                f'<geom type="cylinder" size="{r * 0.4} {hz * 0.35}" pos="0 0 {hz * 0.65}" {v}/>',
            ]
        elif item.shape == "mug":
            shapes = [
                f'<geom type="cylinder" size="{r * 0.9} {hz}" {v}/>',
                f'<geom type="capsule" fromto="{r * 0.9} 0 {hz * 0.5} {r * 0.9} 0 {-hz * 0.5}" '
                f'size="{r * 0.25}" {v}/>',
            ]
    return (
        f'<body name="{body}" pos="0 0 {hz}"><freejoint name="{body}_joint"/>'
        + col
        + "".join(shapes)
        + "</body>"
    )


def _fixture_xml(body: str, fx: Fixture, visual: bool) -> str:
    hx, hy, hz = fx.half
    support = (
        f'<geom name="{body}_col" type="box" size="{_f(fx.half)}" pos="0 0 {hz}" '
        f'contype="{_FIX}" conaffinity="0" rgba="{fx.rgba}" group="3"/>'
    )
    vis = []
    if visual:
        v = f'contype="0" conaffinity="0" rgba="{fx.rgba}"'
        dark = 'contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1"'
        if fx.kind == "plate":
            vis = [f'<geom type="cylinder" size="{max(hx, hy)} {hz}" pos="0 0 {hz}" {v}/>']
        else:
            vis = [f'<geom type="box" size="{_f(fx.half)}" pos="0 0 {hz}" {v}/>']
        if fx.kind == "basket":
            t = 0.006
            for sx, sy, px, py in (
                (hx, t, 0, hy),
                (hx, t, 0, -hy),
                (t, hy, hx, 0),
                (t, hy, -hx, 0),
            ):
                vis.append(
                    f'<geom type="box" size="{sx} {sy} {fx.rim / 2}" '
                    f'pos="{px} {py} {fx.rim / 2}" {v}/>'
                )
        if fx.kind == "stove":
            for px, py in ((0.05, 0.05), (-0.05, -0.05), (0.05, -0.05), (-0.05, 0.05)):
                vis.append(
                    f'<geom type="cylinder" size="0.035 0.002" pos="{px} {py} {2 * hz}" {dark}/>'
                )
        if fx.drawer:
            vis.append(
                f'<geom type="box" size="0.002 {_DRAWER_HALF[1]} 0.04" '
                f'pos="{-hx - 0.001} 0 {_DRAWER_FLOOR + 0.035}" {dark}/>'
            )
    return f'<body name="{body}" mocap="true">' + support + "".join(vis) + "</body>"


def _drawer_xml(visual: bool) -> str:
    dx, dy = _DRAWER_HALF
    rgba = FIXTURES["drawer_cabinet"].rgba
    wood = f'contype="0" conaffinity="0" rgba="{rgba}"'
    vis = ""
    if visual:
        vis = (
            f'<geom type="box" size="{dx} {dy} 0.005" pos="0 0 {_DRAWER_FLOOR - 0.005}" {wood}/>'
            f'<geom type="box" size="0.006 {dy} 0.04" '
            f'pos="{-dx - 0.006} 0 {_DRAWER_FLOOR + 0.03}" {wood}/>'
            f'<geom type="capsule" fromto="{-dx - 0.03} -0.05 {_DRAWER_FLOOR + 0.03} '
            f'{-dx - 0.03} 0.05 {_DRAWER_FLOOR + 0.03}" size="0.008" contype="0" '
            f'conaffinity="0" rgba="0.8 0.8 0.8 1"/>'
        )
    return (
        '<body name="drawer" mocap="true">'
        f'<geom name="drawer_col" type="box" size="{dx} {dy} 0.005" '
        f'pos="0 0 {_DRAWER_FLOOR - 0.005}" contype="{_FIX}" conaffinity="0" group="3" '
        f'rgba="{rgba}"/>' + vis + "</body>"
    )


def scene_mjcf(spec: TaskSpec, timestep: float = 0.01, visual: bool = False) -> str:
    """The scenario's MJCF text. `visual` adds look-only geoms (for rendering; the MJX
    model is built without them so that every scenario has the same structure)."""
    objs, fixes = _slots(spec)
    bodies = [panda.arm_mjcf(contype=_ARM, conaffinity=0)]
    for i, name in enumerate(fixes):
        bodies.append(_fixture_xml(f"fixture{i}", FIXTURES[name or "plate"], visual and bool(name)))
    bodies.append(_drawer_xml(visual and any(x and FIXTURES[x].drawer for x in fixes)))
    for i, name in enumerate(objs):
        item = ITEMS[name or "chocolate_pudding"]
        bodies.append(_item_xml(f"object{i}", item, _OBJ, _TABLE | _FIX, visual and bool(name)))
    bodies.append(_item_xml("obstacle", ITEMS[spec.obstacle], 0, _TABLE | _ARM | _OBJ, visual))
    return f"""<mujoco model="{spec.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="4" ls_iterations="8" integrator="implicitfast">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="480" offheight="360"/><quality shadowsize="2048"/></visual>
  <default><geom solref="0.01 1" friction="0.8 0.01 0.001"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.7 0.58" rgb2="0.74 0.66 0.54"
      width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0 -0.5 2" dir="0 0.25 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="-1 0.5 1.5" dir="0.6 -0.3 -1" diffuse="0.3 0.3 0.3"/>
    <camera name="front" pos="0.75 0 0.75" xyaxes="0 1 0 -0.65 0 0.76" fovy="60"/>
    <geom name="table" type="plane" size="0.8 0.8 0.05" material="table"
      contype="{_TABLE}" conaffinity="0"/>
    {"".join(bodies)}
  </worldbody>
</mujoco>"""
