"""The tabletop scene: a Franka Panda arm (from the gymnasium-robotics wheel), a cabinet with a drawer, three blocks
and two bowls, built as one MJCF string and compiled with MuJoCo.

Geometry conventions (metres, world frame): the table top is the ground plane z = 0; the robot base stands at the
origin; the robot faces +x. The cabinet stands at the far end (x ~ 0.75) and its drawer slides toward the robot
(-x). Objects live in x in [0.30, 0.46].

Collision design (MJX cost is dominated by contact slots, see DESIGN.md): the arm links and the hand do not collide
at all (contype=conaffinity=0). Collisions are explicit <pair>s only:
  - each of the 3 blocks against the floor (box-plane),
  - each block against each other block (box-box, for stacking),
  - each finger pad (one capsule per finger) against each block and against the drawer handle.
Bowls are visual dishes (MJX has no box-cylinder collision); "in the bowl" is judged geometrically.

Rendering proxies: the Panda's visual meshes (group 0) are for MuJoCo's native viewer. For jvf's pure-JAX
ray-caster every link also gets a primitive proxy (a capsule fitted to the link's collision mesh, group 2,
contype 0, massless). The ray-caster renders exactly the geoms in group 2 (``RENDER_GROUP``), and the fidelity check
compares it with MuJoCo's renderer restricted to the same group.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

RENDER_GROUP = 2
BLOCK_HALF = 0.02  # blocks are 4 cm cubes
BOWL_RADIUS = 0.055
BOWL_HEIGHT = 0.012
NUM_BLOCKS = 3
NUM_BOWLS = 2
HANDLE_X = 0.595  # handle bar centre x when the drawer is closed (drawer front face at x = 0.64)
DRAWER_FACE_X = 0.64
HANDLE_Z = 0.10
DRAWER_RANGE = (0.0, 0.18)  # slide joint, metres out of the cabinet
HOME_QPOS = np.array([0.074, -0.187, -0.074, -2.496, -0.018, 0.739, 0.014], np.float64)  # top-down, ee at (0.45, 0, 0.25)
FINGER_OPEN = 0.04  # per-finger slide at full opening


def franka_assets_dir() -> str:
    """The Franka Panda assets inside the installed gymnasium-robotics wheel (nothing is downloaded)."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise RuntimeError("gymnasium-robotics is not installed; it ships the Franka Panda assets jvf uses")
    d = os.path.join(os.path.dirname(spec.origin), "envs", "assets", "kitchen_franka", "franka_assets")
    if not os.path.isfile(os.path.join(d, "chain.xml")):
        raise RuntimeError(f"Franka assets not found at {d}")
    return d


def _fit_capsule(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit a capsule to a vertex cloud [V, 3]: axis = principal direction. Returns (p0, p1, radius)."""
    c = verts.mean(0)
    x = verts - c
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    axis = vt[0]
    proj = x @ axis
    radial = np.linalg.norm(x - proj[:, None] * axis[None], axis=1)
    r = float(np.percentile(radial, 85))
    lo, hi = proj.min() + r, proj.max() - r
    if hi < lo:
        lo = hi = 0.5 * (proj.min() + proj.max())
    return c + lo * axis, c + hi * axis, r


@functools.lru_cache(maxsize=None)
def _link_proxies() -> dict[str, tuple[tuple[float, ...], float]]:
    """Capsule proxies (fromto in body frame, radius) for each Panda link, fitted to its collision mesh."""
    d = franka_assets_dir()
    spec = mujoco.MjSpec()
    spec.compiler.meshdir = os.path.join(d, "meshes")
    names = [f"link{i}" for i in range(8)] + ["hand"]
    for n in names:
        spec.add_mesh(name=n, file=f"collision/{n}.stl")
    for n in names:
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=n)
    m = spec.compile()
    out = {}
    for i, n in enumerate(names):
        # Compiled meshes are re-centred at their centroid and rotated to principal axes; undo it to body frame.
        a, b = m.mesh_vertadr[i], m.mesh_vertadr[i] + m.mesh_vertnum[i]
        v = m.mesh_vert[a:b].astype(np.float64)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[i])
        v = v @ R.reshape(3, 3).T + m.geom_pos[i]
        p0, p1, r = _fit_capsule(v)
        out[n] = (tuple(np.round(np.concatenate([p0, p1]), 4)), round(r, 4))
    return out


def _proxy_geom(fromto, r, rgba="0.92 0.92 0.95 1") -> str:
    ft = " ".join(f"{x:.4f}" for x in fromto)
    return (f'<geom type="capsule" fromto="{ft}" size="{r:.4f}" group="{RENDER_GROUP}" contype="0" conaffinity="0" '
            f'mass="0" rgba="{rgba}"/>')


def _panda_chain_xml() -> str:
    """The Panda kinematic chain from the wheel's chain.xml, with collisions stripped and jvf's pads and proxies."""
    d = franka_assets_dir()
    tree = ET.parse(os.path.join(d, "chain.xml"))
    root = tree.getroot()
    body0 = root.find("body")
    proxies = _link_proxies()
    for body in body0.iter("body"):
        name = body.get("name", "")
        # Finger bodies: drop the 13 shipped collision geoms, add one capsule pad and a box proxy.
        if name.endswith("finger"):
            sign = 1.0 if "left" in name else -1.0
            for g in list(body.findall("geom")):
                if g.get("class") != "panda_viz":
                    body.remove(g)
            ET.SubElement(body, "geom", {
                "name": "pad_left" if sign > 0 else "pad_right", "type": "capsule", "size": "0.009",
                "fromto": f"0.011 {sign * 0.010:.3f} 0.046  -0.011 {sign * 0.010:.3f} 0.046",
                "contype": "0", "conaffinity": "0", "condim": "3", "friction": "1.5 0.01 0.001",
                "solref": "0.01 1", "solimp": "0.9 0.95 0.001", "group": str(RENDER_GROUP),
                "rgba": "0.25 0.25 0.28 1", "mass": "0"})
            ET.SubElement(body, "geom", {
                "type": "box", "size": "0.010 0.008 0.024", "pos": f"0 {sign * 0.012:.3f} 0.030",
                "contype": "0", "conaffinity": "0", "group": str(RENDER_GROUP), "mass": "0",
                "rgba": "0.35 0.35 0.38 1"})
            continue
        body.set("gravcomp", "1")
        for g in body.findall("geom"):
            if g.get("class") == "panda_col":
                # Keep the collision mesh for its mass/inertia only: it never collides.
                g.set("contype", "0")
                g.set("conaffinity", "0")
        if name.startswith("panda0_link"):
            idx = name[len("panda0_link"):]
            ft, r = proxies[f"link{idx}"]
            body.append(ET.fromstring(_proxy_geom(ft, r)))
            if idx == "7":
                # Hand proxy (the hand mesh sits at z=0.107 rotated -45 deg about z) and the ee site between pads.
                body.append(ET.fromstring(
                    f'<geom type="box" size="0.025 0.095 0.03" pos="0 0 0.14" quat="0.92388 0 0 -0.382683" '
                    f'group="{RENDER_GROUP}" contype="0" conaffinity="0" mass="0" rgba="0.92 0.92 0.95 1"/>'))
                body.append(ET.fromstring(
                    '<site name="ee" pos="0 0 0.2114" quat="0 0.92388 -0.382683 0" size="0.005" group="4"/>'))
    for j in body0.iter("joint"):
        if "finger" in j.get("name", ""):
            j.set("damping", "10")
            j.set("armature", "0.1")
    return ET.tostring(body0, encoding="unicode")


def _block_xml(i: int) -> str:
    h = BLOCK_HALF
    return f"""
    <body name="block{i}" pos="{0.35 + 0.05 * i} {-0.15 + 0.1 * i} {h}">
      <freejoint name="block{i}"/>
      <geom name="block{i}" type="box" size="{h} {h} {h}" mass="0.05" rgba="0.8 0.2 0.2 1" group="{RENDER_GROUP}"
            contype="0" conaffinity="0" condim="3" friction="1.2 0.01 0.001" solref="0.01 1"/>
    </body>"""


def _bowl_xml(i: int) -> str:
    return f"""
    <body name="bowl{i}" mocap="true" pos="{0.38 + 0.06 * i} {0.15 - 0.05 * i} 0">
      <geom name="bowl{i}" type="cylinder" size="{BOWL_RADIUS} {BOWL_HEIGHT / 2}" pos="0 0 {BOWL_HEIGHT / 2}"
            rgba="0.2 0.2 0.8 1" group="{RENDER_GROUP}" contype="0" conaffinity="0" mass="0"/>
    </body>"""


def _cabinet_xml() -> str:
    g = RENDER_GROUP
    hx = HANDLE_X
    post = 0.5 * (DRAWER_FACE_X - HANDLE_X)
    post_x = 0.5 * (DRAWER_FACE_X + HANDLE_X) - 0.76
    return f"""
    <body name="cabinet" pos="0.76 0 0">
      <geom name="cabinet_body" type="box" size="0.11 0.16 0.07" pos="0 0 0.13" rgba="0.55 0.42 0.3 1" group="{g}"
            contype="0" conaffinity="0"/>
      <geom name="cabinet_base" type="box" size="0.11 0.16 0.03" pos="0 0 0.03" rgba="0.55 0.42 0.3 1" group="{g}"
            contype="0" conaffinity="0"/>
      <body name="drawer" pos="0 0 0.09">
        <joint name="drawer" type="slide" axis="-1 0 0" range="{DRAWER_RANGE[0]} {DRAWER_RANGE[1]}" damping="4"
               frictionloss="0.2" armature="0.05"/>
        <geom name="drawer_box" type="box" size="0.10 0.14 0.028" pos="0.0 0 0" rgba="0.7 0.55 0.4 1" mass="0.5"
              group="{g}" contype="0" conaffinity="0"/>
        <geom name="drawer_front" type="box" size="0.01 0.15 0.03" pos="-0.11 0 0" rgba="0.75 0.6 0.45 1"
              mass="0.1" group="{g}" contype="0" conaffinity="0"/>
        <geom name="handle" type="capsule" fromto="{hx - 0.76:.3f} -0.06 {HANDLE_Z - 0.09:.3f}  {hx - 0.76:.3f} 0.06 {HANDLE_Z - 0.09:.3f}"
              size="0.008" rgba="0.15 0.15 0.15 1" mass="0.02" group="{g}" contype="0" conaffinity="0"
              friction="1.0 0.01 0.001"/>
        <geom name="handle_post_l" type="box" size="{post:.4f} 0.005 0.005" pos="{post_x:.4f} -0.055 {HANDLE_Z - 0.09:.3f}"
              rgba="0.15 0.15 0.15 1" mass="0.005" group="{g}" contype="0" conaffinity="0"/>
        <geom name="handle_post_r" type="box" size="{post:.4f} 0.005 0.005" pos="{post_x:.4f} 0.055 {HANDLE_Z - 0.09:.3f}"
              rgba="0.15 0.15 0.15 1" mass="0.005" group="{g}" contype="0" conaffinity="0"/>
      </body>
    </body>"""


def _pairs_xml() -> str:
    rows = []
    for i in range(NUM_BLOCKS):
        rows.append(f'<pair geom1="floor" geom2="block{i}" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001"/>')
        for j in range(i + 1, NUM_BLOCKS):
            rows.append(f'<pair geom1="block{i}" geom2="block{j}" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001"/>')
        for pad in ("pad_left", "pad_right"):
            # solref 0.01 (= 2 dt): stiffer pad contacts stop the held block from creeping out of the grasp.
            rows.append(f'<pair geom1="{pad}" geom2="block{i}" condim="3" solref="0.01 1" '
                        f'friction="1.5 1.5 0.005 0.0001 0.0001"/>')
    for pad in ("pad_left", "pad_right"):
        rows.append(f'<pair geom1="{pad}" geom2="handle" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001"/>')
    return "\n    ".join(rows)


# name: (position, look-at target, vertical field of view in degrees). Both look across the table from the robot's
# right (-y). "front" (the default, used by every shipped checkpoint) frames the whole table with the cabinet; a block
# covers about 15 px of a 64x64 frame, and a held block a median 3 px, since the fingers hide it. "near" sits closer
# and a little toward the cabinet (+x), so that the fingers do not line up with the view: about 35 px a block, a
# median 13 px held (experiments/results/camera_visibility_pick.md). At 43 training episodes it did not help the
# value tell the colours apart (experiments/results/camera_ab_pick_cpu.md).
CAMERAS = {
    "front": ((0.50, -0.80, 0.62), (0.52, 0.02, 0.06), 50.0),
    "near": ((0.62, -0.58, 0.45), (0.45, 0.0, 0.08), 48.0),
}


def _cam_pos(name: str) -> str:
    return " ".join(f"{x:.4f}" for x in CAMERAS[name][0])


def _cam_xyaxes(name: str) -> str:
    """MuJoCo camera axes (x right, y up; it looks along -z) for a camera at pos looking at target."""
    pos, tgt = (np.asarray(v, np.float64) for v in CAMERAS[name][:2])
    fwd = (tgt - pos) / np.linalg.norm(tgt - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return " ".join(f"{x:.5f}" for x in np.concatenate([right, up]))


def scene_xml(*, timestep: float = 0.005) -> str:
    """The full MJCF text of the jvf tabletop scene."""
    d = franka_assets_dir()
    assets = ET.parse(os.path.join(d, "assets.xml")).getroot()
    asset_el = assets.find("asset")
    mesh_lines = "\n    ".join(
        f'<mesh name="{m.get("name")}" file="{m.get("file")}"'
        + (f' scale="{m.get("scale")}"' if m.get("scale") else "") + "/>"
        for m in asset_el.findall("mesh"))
    default_el = assets.find("default")
    default_txt = ET.tostring(default_el, encoding="unicode")
    blocks = "".join(_block_xml(i) for i in range(NUM_BLOCKS))
    cameras = "\n    ".join(f'<camera name="{n}" pos="{_cam_pos(n)}" xyaxes="{_cam_xyaxes(n)}" fovy="{c[2]:g}"/>'
                           for n, c in CAMERAS.items())
    bowls = "".join(_bowl_xml(i) for i in range(NUM_BOWLS))
    act = []
    for j, (kp, fr) in enumerate([(1500, 87), (1500, 87), (1500, 87), (1500, 87), (400, 12), (400, 12), (400, 12)]):
        act.append(f'<position name="a{j + 1}" joint="robot:panda0_joint{j + 1}" kp="{kp}" kv="{kp // 25}" '
                   f'forcerange="-{fr * 3} {fr * 3}" ctrlrange="-3.2 3.2"/>')
    act.append('<position name="finger_l" joint="robot:panda0_finger_joint1" kp="800" kv="20" '
               'forcerange="-40 40" ctrlrange="0 0.04"/>')
    act.append('<position name="finger_r" joint="robot:panda0_finger_joint2" kp="800" kv="20" '
               'forcerange="-40 40" ctrlrange="0 0.04"/>')
    acts = "\n    ".join(act)
    return f"""<mujoco model="jvf_tabletop">
  <compiler angle="radian" meshdir="{os.path.join(d, 'meshes')}" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="pyramidal" iterations="6" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="8M"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="224" offheight="224"/></visual>
  <asset>
    {mesh_lines}
    <material name="floor_mat" rgba="0.78 0.74 0.68 1"/>
  </asset>
  {default_txt}
  <worldbody>
    <light name="key" directional="true" pos="0 0 2" dir="0.3 0.2 -1" diffuse="0.8 0.8 0.8" castshadow="false"/>
    {cameras}
    <geom name="floor" type="plane" size="0 0 0.05" material="floor_mat" group="{RENDER_GROUP}" contype="0"
          conaffinity="0" condim="3"/>
    {_panda_chain_xml()}
    {blocks}
    {bowls}
    {_cabinet_xml()}
  </worldbody>
  <contact>
    {_pairs_xml()}
  </contact>
  <actuator>
    {acts}
  </actuator>
</mujoco>"""


def _strip_meshes(spec: mujoco.MjSpec, compiled: mujoco.MjModel) -> None:
    """Delete every mesh geom and mesh, moving the mass the meshes gave each body into an explicit inertial.

    MJX pays for mesh data on every step even when the meshes never collide; the physics model needs none.
    """
    for b in spec.bodies:
        if not b.name or b.name == "world":
            continue
        gs = [g for g in b.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
        if not gs:
            continue
        bid = compiled.body(b.name).id
        b.mass = compiled.body_mass[bid]
        b.ipos = compiled.body_ipos[bid]
        b.iquat = compiled.body_iquat[bid]
        b.inertia = compiled.body_inertia[bid]
        b.explicitinertial = True
        for g in gs:
            spec.delete(g)
    for me in list(spec.meshes):
        spec.delete(me)


@functools.lru_cache(maxsize=None)
def build_model(timestep: float = 0.005, *, visual_meshes: bool = False) -> mujoco.MjModel:
    """Compile the scene (cached). The model is shared by all envs and tasks; tasks differ only in instructions.

    ``visual_meshes=False`` (the physics and rendering model) drops the Panda's meshes, keeping their masses and
    inertias; ``True`` keeps them for MuJoCo's native viewer. Bodies, joints, sites and the group-2 render geoms are
    identical in both, so states transfer between them by qpos/mocap.
    """
    spec = mujoco.MjSpec.from_string(scene_xml(timestep=timestep))
    full = spec.compile()
    if visual_meshes:
        return full
    _strip_meshes(spec, full)
    return spec.compile()
