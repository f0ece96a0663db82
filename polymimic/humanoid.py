"""The SMPL humanoid: skeleton numbers, PD gain table and the MJCF built from them.

Numbers are the neutral-shape SMPL skeleton as published in SMPLSim's BSD-3 MJCF (see
``../shared/reference/smpl_skeleton.md``); nothing here is copied XML. Offsets and geoms are
tabulated in the SMPL native frame (x left, y up, z forward) and converted once, by
:func:`smpl_to_mujoco`, to MuJoCo's z-up frame (x forward, y left, z up).

Body frames are parallel to the world in the T-pose, so every hinge triple turns about the
world x, y, z axes at rest. Bodies are listed in MJCF (depth-first) order; MuJoCo body id =
index + 1 because body 0 is the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class BodySpec:
    name: str
    parent: str | None
    offset_smpl: tuple[float, float, float]  # joint position minus the parent's, SMPL frame [m]
    geom: str  # "box" or "capsule"
    density: float  # kg/m^3
    kp: float  # PD stiffness per hinge [N m / rad]
    kd: float  # PD damping per hinge [N m s / rad]
    box_half_smpl: tuple[float, float, float] = (0.0, 0.0, 0.0)
    box_centre_smpl: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    capsule_child: str | None = None  # capsule runs along the offset to this child ...
    capsule_span: tuple[float, float] = (0.2, 0.8)  # ... between these fractions of it
    capsule_fromto_smpl: tuple[float, ...] | None = None  # or explicitly (Chest)
    hinge_range_deg: float = 180.0


_L, _M = "L_", "R_"

# fmt: off
BODIES: tuple[BodySpec, ...] = (
    BodySpec("Pelvis", None, (-0.0018, -0.2233, 0.0282), "box", 3165.8, 0, 0,
             box_half_smpl=(0.1069, 0.0722, 0.083), box_centre_smpl=(0.0, -0.0121, -0.0055)),
    BodySpec("L_Hip", "Pelvis", (0.0695, -0.0914, -0.0068), "capsule", 2040.8, 800, 80,
             radius=0.0615, capsule_child="L_Knee"),
    BodySpec("L_Knee", "L_Hip", (0.0343, -0.3752, -0.0045), "capsule", 1234.6, 800, 80,
             radius=0.0541, capsule_child="L_Ankle"),
    BodySpec("L_Ankle", "L_Knee", (-0.0136, -0.3980, -0.0437), "box", 449.1, 800, 80,
             box_half_smpl=(0.0483, 0.0464, 0.085), box_centre_smpl=(0.0233, -0.0239, 0.0242)),
    BodySpec("L_Toe", "L_Ankle", (0.0264, -0.0558, 0.1193), "box", 423.2, 500, 50,
             box_half_smpl=(0.0478, 0.02, 0.0496), box_centre_smpl=(-0.0030, 0.0055, 0.0248)),
    BodySpec("R_Hip", "Pelvis", (-0.0677, -0.0905, -0.0043), "capsule", 2040.8, 800, 80,
             radius=0.0606, capsule_child="R_Knee"),
    BodySpec("R_Knee", "R_Hip", (-0.0383, -0.3826, -0.0089), "capsule", 1234.6, 800, 80,
             radius=0.0541, capsule_child="R_Ankle"),
    BodySpec("R_Ankle", "R_Knee", (0.0158, -0.3984, -0.0423), "box", 434.7, 800, 80,
             box_half_smpl=(0.0483, 0.0478, 0.0865), box_centre_smpl=(-0.0212, -0.0174, 0.0256)),
    BodySpec("R_Toe", "R_Ankle", (-0.0254, -0.0481, 0.1233), "box", 407.4, 500, 50,
             box_half_smpl=(0.0479, 0.0216, 0.0493), box_centre_smpl=(0.0042, 0.0045, 0.0227)),
    BodySpec("Torso", "Pelvis", (-0.0025, 0.1090, -0.0267), "capsule", 2040.8, 1000, 100,
             radius=0.0769, capsule_child="Spine", capsule_span=(0.45, 0.55)),
    BodySpec("Spine", "Torso", (0.0055, 0.1352, 0.0011), "capsule", 2040.8, 1000, 100,
             radius=0.0755, capsule_child="Chest", capsule_span=(0.45, 0.55)),
    BodySpec("Chest", "Spine", (0.0015, 0.0529, 0.0254), "capsule", 2040.8, 1000, 100,
             radius=0.1002,
             capsule_fromto_smpl=(-0.0009, 0.0682, -0.0173, -0.0010, 0.0833, -0.0212)),
    BodySpec("Neck", "Chest", (-0.0028, 0.2139, -0.0429), "capsule", 1000.0, 500, 50,
             radius=0.0436, capsule_child="Head"),
    BodySpec("Head", "Neck", (0.0052, 0.0650, 0.0513), "box", 1018.1, 500, 50,
             box_half_smpl=(0.0606, 0.1154, 0.076), box_centre_smpl=(-0.0042, 0.0876, -0.0116)),
    BodySpec("L_Thorax", "Chest", (0.0788, 0.1217, -0.0341), "capsule", 1000.0, 500, 50,
             radius=0.0521, capsule_child="L_Shoulder"),
    BodySpec("L_Shoulder", "L_Thorax", (0.0910, 0.0305, -0.0089), "capsule", 1000.0, 500, 50,
             radius=0.0517, capsule_child="L_Elbow", hinge_range_deg=720.0),
    BodySpec("L_Elbow", "L_Shoulder", (0.2596, -0.0128, -0.0275), "capsule", 1000.0, 500, 50,
             radius=0.0405, capsule_child="L_Wrist", hinge_range_deg=720.0),
    BodySpec("L_Wrist", "L_Elbow", (0.2492, 0.0090, -0.0012), "capsule", 1000.0, 300, 30,
             radius=0.0318, capsule_child="L_Hand"),
    BodySpec("L_Hand", "L_Wrist", (0.0840, -0.0082, -0.0149), "box", 400.6, 300, 30,
             box_half_smpl=(0.0585, 0.0158, 0.0538), box_centre_smpl=(0.0493, 0.0010, -0.0058)),
    BodySpec("R_Thorax", "Chest", (-0.0818, 0.1188, -0.0386), "capsule", 1000.0, 500, 50,
             radius=0.0511, capsule_child="R_Shoulder"),
    BodySpec("R_Shoulder", "R_Thorax", (-0.0960, 0.0326, -0.0091), "capsule", 1000.0, 500, 50,
             radius=0.0531, capsule_child="R_Elbow", hinge_range_deg=720.0),
    BodySpec("R_Elbow", "R_Shoulder", (-0.2537, -0.0133, -0.0214), "capsule", 1000.0, 500, 50,
             radius=0.0408, capsule_child="R_Wrist", hinge_range_deg=720.0),
    BodySpec("R_Wrist", "R_Elbow", (-0.2553, 0.0078, -0.0056), "capsule", 1000.0, 300, 30,
             radius=0.0326, capsule_child="R_Hand"),
    BodySpec("R_Hand", "R_Wrist", (-0.0846, -0.0061, -0.0103), "box", 403.7, 300, 30,
             box_half_smpl=(0.0569, 0.0164, 0.0546), box_centre_smpl=(-0.0462, -0.0009, -0.0079)),
)
# fmt: on

BODY_NAMES: tuple[str, ...] = tuple(b.name for b in BODIES)
NUM_BODIES = len(BODIES)  # 24
BODY_INDEX = {name: i for i, name in enumerate(BODY_NAMES)}
PARENTS: tuple[int, ...] = tuple(-1 if b.parent is None else BODY_INDEX[b.parent] for b in BODIES)

# Canonical SMPL joint order (AMASS pose vectors) <-> MJCF body order.
SMPL_JOINT_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "R_Hip", "Torso", "L_Knee", "R_Knee", "Spine", "L_Ankle", "R_Ankle",
    "Chest", "L_Toe", "R_Toe", "Neck", "L_Thorax", "R_Thorax", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)  # fmt: skip
SMPL_TO_MJCF: tuple[int, ...] = tuple(BODY_INDEX[n] for n in SMPL_JOINT_NAMES)
MJCF_TO_SMPL: tuple[int, ...] = tuple(SMPL_JOINT_NAMES.index(n) for n in BODY_NAMES)

HINGE_AXES = ("x", "y", "z")
JOINT_NAMES: tuple[str, ...] = tuple(f"{b.name}_{a}" for b in BODIES[1:] for a in HINGE_AXES)
NUM_DOF = len(JOINT_NAMES)  # 69 actuated hinges
NQ = 7 + NUM_DOF  # free root (pos xyz, quat wxyz) + hinges = 76
NV = 6 + NUM_DOF  # 75
KP = np.repeat([b.kp for b in BODIES[1:]], 3).astype(np.float64)
KD = np.repeat([b.kd for b in BODIES[1:]], 3).astype(np.float64)
TORQUE_LIMIT = 500.0  # N m per hinge, ProtoMotions v3's SMPL effort limit
ARMATURE = 0.02  # the MJCF's; simulation uses SimConfig.armature (kg m^2)

FOOT_BODIES = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
KEYPOINT_BODIES = ("L_Ankle", "R_Ankle", "L_Toe", "R_Toe", "L_Hand", "R_Hand", "Head")

# Body pairs that overlap at rest or in ordinary poses (parent-child pairs are excluded by MuJoCo).
CONTACT_EXCLUSIONS = (
    ("Torso", "Chest"), ("Head", "Chest"), ("R_Knee", "R_Toe"), ("R_Knee", "L_Ankle"),
    ("R_Knee", "L_Toe"), ("L_Knee", "L_Toe"), ("L_Knee", "R_Ankle"), ("L_Knee", "R_Toe"),
    ("L_Shoulder", "Chest"), ("R_Shoulder", "Chest"),
)  # fmt: skip

# Lowest geometry point below the pelvis joint in the T-pose is 1.1600 m (foot boxes); see
# tests/test_humanoid.py, which measures it from the built model.
TPOSE_PELVIS_HEIGHT = 0.9367
DEFAULT_TIMESTEP = 1.0 / 60.0


def smpl_to_mujoco(v) -> np.ndarray:
    """SMPL native (x left, y up, z forward) -> MuJoCo (x forward, y left, z up); a rotation."""
    v = np.asarray(v, dtype=np.float64)
    return v[..., [2, 0, 1]]


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in np.ravel(v))


def _geom_xml(body: BodySpec, prefix: str, ghost: bool) -> str:
    if ghost:
        common = 'contype="0" conaffinity="0" density="1" group="1" rgba="0.3 0.8 0.3 0.35"'
    else:
        contype = 7 if body.geom == "box" else 1
        common = (
            f'contype="{contype}" conaffinity="1" density="{body.density:g}" '
            'condim="3" margin="0.001" rgba="0.8 0.6 0.4 1"'
        )
    name = f'name="{prefix}{body.name}"'
    if body.geom == "box":
        size = smpl_to_mujoco(body.box_half_smpl)
        pos = smpl_to_mujoco(body.box_centre_smpl)
        return f'<geom {name} type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" {common}/>'
    if body.capsule_fromto_smpl is not None:
        ends = np.asarray(body.capsule_fromto_smpl).reshape(2, 3)
        fromto = smpl_to_mujoco(ends)
    else:
        child = BODIES[BODY_INDEX[body.capsule_child]]
        off = smpl_to_mujoco(child.offset_smpl)
        a, b = body.capsule_span
        fromto = np.stack([a * off, b * off])
    return f'<geom {name} type="capsule" size="{body.radius:g}" fromto="{_fmt(fromto)}" {common}/>'


def _body_xml(index: int, prefix: str, ghost: bool, depth: int) -> str:
    body = BODIES[index]
    ind = "  " * depth
    if body.parent is None:
        pos = (0.0, 0.0, TPOSE_PELVIS_HEIGHT)
        joints = f'{ind}  <freejoint name="{prefix}root"/>\n'
    else:
        pos = smpl_to_mujoco(body.offset_smpl)
        lim = body.hinge_range_deg
        joints = "".join(
            f'{ind}  <joint name="{prefix}{body.name}_{a}" type="hinge" axis="{ax}" '
            f'range="{-lim:g} {lim:g}"/>\n'
            for a, ax in zip(HINGE_AXES, ("1 0 0", "0 1 0", "0 0 1"), strict=True)
        )
    children = [i for i, p in enumerate(PARENTS) if p == index]
    inner = "".join(_body_xml(c, prefix, ghost, depth + 1) for c in children)
    return (
        f'{ind}<body name="{prefix}{body.name}" pos="{_fmt(pos)}">\n'
        f"{joints}{ind}  {_geom_xml(body, prefix, ghost)}\n{inner}{ind}</body>\n"
    )


def build_mjcf(timestep: float = DEFAULT_TIMESTEP, ghost: bool = False) -> str:
    """MJCF text of the SMPL humanoid on a floor.

    ``ghost=True`` adds a second, non-colliding, massless-looking copy named ``ghost_*`` that
    is only ever posed kinematically (for drawing the reference beside the simulated body).
    """
    if not (0 < timestep <= 0.05):
        raise ValueError(f"timestep must be in (0, 0.05] s, got {timestep}")
    actuators = "\n".join(
        f'    <position name="{j}" joint="{j}" kp="{kp:g}" kv="{kd:g}" '
        f'forcerange="{-TORQUE_LIMIT:g} {TORQUE_LIMIT:g}" ctrlrange="-12.6 12.6"/>'
        for j, kp, kd in zip(JOINT_NAMES, KP, KD, strict=True)
    )
    excludes = "\n".join(f'    <exclude body1="{a}" body2="{b}"/>' for a, b in CONTACT_EXCLUSIONS)
    ghost_body = ""
    if ghost:
        # A mocap-free, kinematic copy: its own free joint, never stepped by physics.
        ghost_body = _body_xml(0, "ghost_", True, 2)
    return f"""<mujoco model="smpl_humanoid">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{timestep:.10g}" integrator="implicitfast"/>
  <size memory="8M"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <joint armature="{ARMATURE:g}" stiffness="0" damping="0" limited="true"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.28 0.32" rgb2="0.35 0.38 0.42"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.6 0.75 0.9" rgb2="0.1 0.15 0.2"
             width="256" height="256"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 6" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="1"
          condim="3"/>
    <camera name="track" mode="trackcom" pos="0.3 -3.2 1.3" xyaxes="1 0 0 0 0.35 1"/>
{_body_xml(0, "", False, 2)}{ghost_body}  </worldbody>
  <contact>
{excludes}
  </contact>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""


def load_model(timestep: float = DEFAULT_TIMESTEP, ghost: bool = False) -> mujoco.MjModel:
    """Compile the humanoid; checks the layout every other module relies on."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(timestep, ghost))
    expected_nq = NQ * (2 if ghost else 1)
    if model.nq != expected_nq or model.nu != NUM_DOF:
        raise RuntimeError(f"humanoid layout broke: nq={model.nq}, nu={model.nu}")
    return model


def geom_lowest_z(model: mujoco.MjModel, geom_xpos, geom_xmat, geom_ids=None) -> np.ndarray:
    """Lowest world z of each box/capsule/sphere geom; (..., ngeom) for (..., ngeom, 3|9) inputs.

    Planes are reported as +inf so they never count as the body's lowest point.
    """
    ids = np.arange(model.ngeom) if geom_ids is None else np.asarray(geom_ids)
    pos_z = np.asarray(geom_xpos)[..., ids, 2]
    rz = np.asarray(geom_xmat).reshape(*np.shape(geom_xmat)[:-1], 3, 3)[..., ids, 2, :]
    size = model.geom_size[ids]
    gtype = model.geom_type[ids]
    box = pos_z - np.sum(np.abs(rz) * size, axis=-1)
    capsule = pos_z - np.abs(rz[..., 2]) * size[:, 1] - size[:, 0]
    sphere = pos_z - size[:, 0]
    out = np.where(gtype == mujoco.mjtGeom.mjGEOM_BOX, box, np.inf)
    out = np.where(gtype == mujoco.mjtGeom.mjGEOM_CAPSULE, capsule, out)
    out = np.where(gtype == mujoco.mjtGeom.mjGEOM_SPHERE, sphere, out)
    return out


def humanoid_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    """Geoms of the simulated humanoid (not the floor, not the ghost)."""
    ids = [model.geom(f"{name}").id for name in BODY_NAMES]
    return np.asarray(ids)
