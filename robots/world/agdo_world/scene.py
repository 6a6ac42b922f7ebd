"""MJCF of one scene of the simulated cell, built from the scene file that agdo writes
(`agdo_core::world::scene`, schema `agdo.world-scene/1`): the table with its painted texture,
the cloth as a MuJoCo flex (`flexcomp` of type `direct`: the scene's vertices and triangles,
texture coordinates, mass, thickness as contact radius, friction, self-collision, edge
equality constraints for an inextensible cloth with damping), the rails, the hooks and the
tissue box as static geoms, the distractors on the table (mugs and boxes, which the cloth
collides with), the room's key light (casting shadows, placed per seed) and a dim fill, the
camera with the calibration's intrinsics, and per arm a kinematic Franka Hand (mocap bodies:
the hand and its two fingers with the fingertip pads' real extent; see `physics.py` for how
they meet the table and the cloth) with inactive `connect` slots that hold cloth vertices
while the gripper is closed on them, and slots that pin cloth lying over a rail while the
rail's static friction holds it (see `physics.py`)."""

from __future__ import annotations

import json
import math
import os

SCHEMA = "agdo.world-scene/1"
ARMS = ("left", "right")
# Tucked vertices of a tissue are held by slots of their own.
CLOTH = "cloth"
# How many cloth vertices a rail's static friction can hold at once.
BAR_SLOTS = 64


def load(path: str) -> dict:
    with open(path, encoding="utf-8") as f:
        scene = json.load(f)
    if scene.get("schema") != SCHEMA:
        raise ValueError(f"scene {path}: schema {scene.get('schema')!r}, expected {SCHEMA!r}")
    n = len(scene["cloth"]["vertices"])
    if n == 0 or any(len(t) != 3 or max(t) >= n or min(t) < 0 for t in scene["cloth"]["triangles"]):
        raise ValueError(f"scene {path}: triangles must index the {n} cloth vertices")
    scene["dir"] = os.path.dirname(os.path.abspath(path))
    return scene


def _f(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def mj_camera_quat(optical_xyzw) -> list[float]:
    """MuJoCo cameras look along -z with +y up; the optical frame looks along +z with +y down:
    the camera body is the optical frame turned by pi about its x axis. Returns w, x, y, z."""
    x, y, z, w = optical_xyzw
    # q * (w=0, x=1, y=0, z=0)
    return [-x, w, z, -y]


def yaw_quat(yaw: float) -> list[float]:
    """Top-down hand (pi about x) turned by yaw about z, MuJoCo order w, x, y, z."""
    c, s = math.cos(yaw / 2), math.sin(yaw / 2)
    # Rz(yaw) * Rx(pi) = (c, 0, 0, s) * (0, 1, 0, 0)
    return [0.0, c, s, 0.0]


def _hook_geoms(i: int, hook: dict, friction: float) -> list[str]:
    """A hook (`agdo_core::geometry::HookSpec`): the peg along world x from its tip at `x` to
    its mount `length` further on, its tip turned up by `tip_rise`, and the mount's rod from
    above down to the peg (nothing stands on the table)."""
    r, rise = hook["radius"], hook["tip_rise"]
    tx, y, z = hook["x"], hook["y"], hook["z"]
    bx = tx + hook["length"]
    return [
        f'<geom name="hook_{i}_mount" type="capsule" fromto="{_f([bx, y, z - r, bx, y, z + 0.5])}" size="0.012" '
        f'rgba="0.6 0.6 0.62 1" friction="{friction}"/>',
        f'<geom name="hook_{i}" type="capsule" fromto="{_f([bx, y, z, tx, y, z])}" size="{r}" '
        f'rgba="0.75 0.75 0.78 1" friction="{friction}"/>',
        f'<geom name="hook_{i}_tip" type="capsule" fromto="{_f([tx, y, z, tx, y, z + rise])}" size="{r}" '
        f'rgba="0.75 0.75 0.78 1" friction="{friction}"/>',
    ]


def build_xml(scene: dict) -> str:
    """The MJCF text of the scene."""
    d = scene["dir"]
    ph = scene["physics"]
    cloth = scene["cloth"]
    mat = cloth["material"]
    intr = scene["intrinsics"]
    tz = scene["table_z"]
    tcx, tcy = scene["table_centre"]
    tsx, tsy = scene["table_size"]
    w, h = intr["width"], intr["height"]
    cam_q = mj_camera_quat(scene["camera_quaternion"])
    # Principal point as an offset from the image centre (MuJoCo's principalpixel).
    ppx, ppy = (w - 1) / 2 - intr["ppx"], (h - 1) / 2 - intr["ppy"]
    pixel = 3e-6
    points = [c for v in cloth["vertices"] for c in v]
    elements = [i for t in cloth["triangles"] for i in t]
    # Texture coordinate (0, 0) is the first pixel of the texture's first row.
    texcoord = [c for uv in cloth["texcoords"] for c in uv]
    held = int(scene["gripper"]["max_held"])
    fixtures = []
    for i, rail in enumerate(scene.get("rails", [])):
        fixtures.append(
            f'<geom name="rail_{i}" type="cylinder" size="{rail["radius"]} {rail["length"] / 2}" '
            f'pos="{_f([rail["x"], rail["y"], rail["z"]])}" quat="0.7071068 0 0.7071068 0" '
            f'rgba="0.75 0.75 0.78 1" friction="{mat["friction"]}"/>'
        )
        for k, sign in enumerate((-1, 1)):
            px = rail["x"] + sign * rail["length"] / 2
            fixtures.append(
                f'<geom name="rail_{i}_post_{k}" type="cylinder" size="0.01 {(rail["z"] - tz) / 2}" '
                f'pos="{_f([px, rail["y"], (rail["z"] + tz) / 2])}" rgba="0.6 0.6 0.62 1" contype="0" conaffinity="0"/>'
            )
    for i, hook in enumerate(scene.get("hooks", [])):
        fixtures.extend(_hook_geoms(i, hook, mat["friction"]))
    box = scene.get("tissue_box")
    if box:
        fixtures.append(
            f'<geom name="tissue_box" type="box" size="{_f(box["half_size"])}" pos="{_f(box["centre"])}" '
            f'euler="0 0 {box["yaw"]}" rgba="{_f(box["rgba"])}" friction="{mat["friction"]}"/>'
        )
    for i, dis in enumerate(scene.get("distractors", [])):
        hs = dis["half_size"]
        size = _f(hs) if dis["shape"] == "box" else _f([hs[0], hs[2]])
        fixtures.append(
            f'<geom name="distractor_{i}" type="{dis["shape"]}" size="{size}" pos="{_f(dis["centre"])}" '
            f'euler="0 0 {dis["yaw"]}" rgba="{_f(dis["rgba"])}" friction="{mat["friction"]}"/>'
        )
    look = scene["camera_look"]
    lx, ly, lz = look["light_position"]
    ldir = [tcx - lx, tcy - ly, tz - lz]
    hand = scene["gripper"]
    # A finger: the pad's width across, the finger's thickness, from the fingertips' lower
    # edge up 54 mm (the finger's length), in the finger body's frame at the TCP.
    finger_half_len = 0.027
    finger_z = -hand["tip_below_tcp"] + finger_half_len
    hands = []
    for arm in ARMS:
        hands.append(
            f'<body name="{arm}_hand" mocap="true" pos="0 0 0.6">'
            f'<geom type="box" size="0.03 0.1 0.035" pos="0 0 -0.09" rgba="0.9 0.9 0.92 1" contype="0" conaffinity="0"/>'
            f'<geom type="cylinder" size="0.04 0.03" pos="0 0 -0.16" rgba="0.85 0.85 0.87 1" contype="0" conaffinity="0"/>'
            f"</body>"
        )
        for k in range(2):
            hands.append(
                f'<body name="{arm}_finger_{k}" mocap="true" pos="0 0 0.6">'
                f'<geom type="box" size="{hand["pad_half_width"]} {hand["finger_half_thickness"]} {finger_half_len}" '
                f'pos="0 0 {-finger_z}" rgba="0.25 0.25 0.27 1" contype="0" conaffinity="0"/>'
                f"</body>"
            )
    slots = []
    for arm in ARMS:
        for k in range(held):
            slots.append(f'<connect name="{arm}_hold_{k}" body1="{arm}_hand" body2="{CLOTH}_0" anchor="0 0 0" active="false"/>')
    # Cloth at rest on a rail is held there by slots of its own while the rail's friction
    # holds it (static friction, see `physics.py`).
    for k in range(BAR_SLOTS if scene.get("rails") else 0):
        slots.append(f'<connect name="bar_hold_{k}" body1="world" body2="{CLOTH}_0" anchor="0 0 0" active="false"/>')
    for k, v in enumerate(cloth["tucked"]):
        slots.append(f'<connect name="tuck_{k}" body1="world" body2="{CLOTH}_{v}" anchor="{_f(cloth["vertices"][v])}" active="true"/>')
    return f"""<mujoco model="agdo cell: {scene['category']}">
  <compiler angle="radian"/>
  <option timestep="{ph['timestep']}" solver="CG" integrator="implicitfast" iterations="{ph['iterations']}" tolerance="{ph['tolerance']}" cone="pyramidal"/>
  <size memory="256M"/>
  <visual>
    <global offwidth="{w}" offheight="{h}"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <map znear="0.05" zfar="5"/>
  </visual>
  <asset>
    <texture name="table_tex" type="2d" file="{os.path.join(d, scene['table_texture'])}"/>
    <material name="table_mat" texture="table_tex" texrepeat="1 1" texuniform="false" specular="0" shininess="0"/>
    <texture name="cloth_tex" type="2d" file="{os.path.join(d, cloth['texture'])}"/>
    <material name="cloth_mat" texture="cloth_tex" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light pos="{_f([lx, ly, lz])}" dir="{_f(ldir)}" diffuse="{_f([look['light_diffuse']] * 3)}" specular="0 0 0" castshadow="true"/>
    <light pos="{_f([tcx, tcy, tz + 2.5])}" dir="0 0 -1" diffuse="0.15 0.15 0.15" specular="0 0 0" castshadow="false"/>
    <geom name="table" type="plane" size="{tsx / 2} {tsy / 2} 0.05" pos="{_f([tcx, tcy, tz])}" material="table_mat" friction="{mat['friction']}"/>
    {''.join(fixtures)}
    <camera name="cam" mode="fixed" pos="{_f(scene['camera_position'])}" quat="{_f(cam_q)}"
            resolution="{w} {h}" sensorsize="{w * pixel} {h * pixel}" focalpixel="{intr['fx']} {intr['fy']}"
            principalpixel="{ppx} {ppy}"/>
    {''.join(hands)}
    <flexcomp name="{CLOTH}" type="direct" dim="2" radius="{mat['thickness'] / 2}" mass="{cloth['mass_kg']}"
              point="{_f(points)}" element="{' '.join(map(str, elements))}" texcoord="{_f(texcoord)}" material="cloth_mat">
      <contact selfcollide="auto" condim="3" friction="{mat['friction']}" solref="{ph.get('contact_solref', '0.01 1')}" margin="{ph.get('contact_margin', 0)}"/>
      <edge equality="true" damping="{mat['damping']}"/>
    </flexcomp>
  </worldbody>
  <equality>
    {''.join(slots)}
  </equality>
</mujoco>
"""
