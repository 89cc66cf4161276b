"""URDF models of the executor's robot, generated from the numbers in code.

Three models are written:

- ``arm``: a 6-DOF arm with the RB5-850's joint layout, link masses and centres
  of mass (``../shared/data/rb5-850-kinematics.md``) ending in a ``flange``
  link.  Link shapes are plain cylinders (they render fast); only the
  kinematic and inertial numbers carry over from the manufacturer's file.
- ``hand``: an 11-DOF three-finger hand.  Fingers 1 and 2 each have a spread
  joint (about the palm normal) and three flexion joints; the thumb has three
  flexion joints.  A massless ``grasp_centre`` link marks the point the laser
  and the Cartesian commands refer to.
- ``robot``: both in one file with a *fixed joint* between flange and palm (a
  constraint weld between two bodies sags by millimetres under load).

Hand frame (also the grasp-centre frame): ``z`` is the palm normal pointing
away from the fingers, so with the gripper pointing down the hand frame is
aligned with the table frame.  The thumb sits on the ``-x`` side and closes
toward ``+x``; fingers 1 (``+y``) and 2 (``-y``) sit on the ``+x`` side.

Every finger hangs along ``-z`` of its own frame when its flexion angles are
zero; its local ``+x`` points outward (away from the palm centre) and positive
flexion about local ``+y`` curls the tip inward (toward local ``-x``).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Sequence
from xml.sax.saxutils import quoteattr

Vec3 = tuple[float, float, float]

# --------------------------------------------------------------------------
# Arm: RB5-850 joint layout (rb5-850-kinematics.md).
# --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ArmJoint:
    """One revolute joint of the arm and the link it moves."""

    name: str
    origin: Vec3  # m, in the parent link frame
    axis: Vec3
    effort: float  # N·m
    velocity: float  # rad/s
    link_mass: float  # kg
    link_com: Vec3  # m, in the child link frame
    # A cylinder standing for the child link's shape: (centre xyz, rpy, radius, length).
    shape: tuple[Vec3, Vec3, float, float]


ARM_BASE_MASS: Final = 4.0  # kg, link0 (fixed to the table; its mass does not matter)

#: The six joints, base to wrist.  Efforts: the public file's 10 N·m cannot
#: hold the arm up; these are the values the kinematics note reports working.
ARM_JOINTS: Final[tuple[ArmJoint, ...]] = (
    ArmJoint("base", (0, 0, 0.1692), (0, 0, 1), 200, 3.14, 4.147,
             (0.000057, -0.005795, -0.034516), ((0, 0, -0.04), (0, 0, 0), 0.06, 0.10)),
    ArmJoint("shoulder", (0, 0, 0), (0, 1, 0), 200, 3.14, 9.633,
             (0, -0.121603, 0.212933), ((0, -0.12, 0.2125), (0, 0, 0), 0.05, 0.425)),
    ArmJoint("elbow", (0, 0, 0.425), (0, 1, 0), 120, 3.14, 3.915,
             (0, -0.015845, 0.202568), ((0, -0.015, 0.196), (0, 0, 0), 0.04, 0.392)),
    ArmJoint("wrist1", (0, 0, 0.392), (0, 1, 0), 40, 3.14, 1.452,
             (0, -0.106332, 0.025881), ((0, -0.06, 0), (math.pi / 2, 0, 0), 0.04, 0.12)),
    ArmJoint("wrist2", (0, -0.1107, 0.1107), (0, 0, 1), 40, 3.14, 1.454,
             (0, -0.025911, -0.004363), ((0, 0, 0), (0, 0, 0), 0.04, 0.08)),
    ArmJoint("wrist3", (0, 0, 0), (0, 1, 0), 40, 3.14, 0.243,
             (0, -0.079964, -0.000494), ((0, -0.06, 0), (math.pi / 2, 0, 0), 0.035, 0.07)),
)

#: Tool flange offset from link6 (m); the tool axis is link6's -y.
FLANGE_OFFSET: Final[Vec3] = (0.0, -0.0967, 0.0)

#: Fixed flange -> palm rotation: maps the hand's +z (palm normal, away from
#: the fingers) onto link6's +y, so the fingers point along the tool axis -y.
FLANGE_TO_PALM_RPY: Final[Vec3] = (-math.pi / 2, 0.0, 0.0)

# --------------------------------------------------------------------------
# Hand geometry (m, kg).
# --------------------------------------------------------------------------

PALM_SIZE: Final[Vec3] = (0.09, 0.09, 0.03)  # x, y, thickness; top face at the flange
PALM_MASS: Final = 0.6
#: Grasp centre below the flange (the kinematics note's 12.5 cm).
GRASP_CENTRE_DEPTH: Final = 0.125
FINGER_ROOT_Y: Final = 0.02  # fingers 1/2 spread-joint offset from the palm's x-z plane
KNUCKLE_LENGTH: Final = 0.035  # spread joint -> proximal flexion joint, outward
THUMB_ROOT_X: Final = -0.035  # thumb's proximal flexion joint
#: Phalanx lengths: proximal, middle, distal.
PHALANX_LENGTH: Final[tuple[float, float, float]] = (0.05, 0.035, 0.03)
PHALANX_MASS: Final[tuple[float, float, float]] = (0.04, 0.03, 0.02)
PAD_WIDTH: Final = 0.02  # along the flexion axis
PAD_THICKNESS: Final = 0.012  # along the closing direction
#: Flexion joint ranges (rad); negative opens outward.
FLEX_LIMITS: Final[tuple[tuple[float, float], ...]] = ((-0.8, 1.7), (-0.3, 1.8), (-0.3, 1.6))
SPREAD_LIMITS: Final[tuple[float, float]] = (-1.75, 1.75)
#: Joint effort limits (N·m).  The thumb opposes two fingers in the parallel
#: and envelope postures, so it gets twice the torque of each finger.
FINGER_EFFORT: Final = 2.0
THUMB_EFFORT: Final = 4.0
SPREAD_EFFORT: Final = 4.0
FINGER_VELOCITY: Final = 4.0  # rad/s

#: Finger names in the order the hand's tables use.
FINGERS: Final[tuple[str, ...]] = ("f1", "f2", "thumb")
FLEX_NAMES: Final[tuple[str, ...]] = ("proximal", "middle", "distal")

#: Lateral friction of the finger links (measured here: about 1.2 grips well).
FINGER_FRICTION: Final = 1.2


def _f(v: float) -> str:
    return f"{v:.6g}"


def _xyz(v: Sequence[float]) -> str:
    return " ".join(_f(x) for x in v)


def _inertial(mass: float, com: Vec3, ixx: float, iyy: float, izz: float) -> str:
    return (
        f'    <inertial><origin xyz="{_xyz(com)}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
        f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>'
        "</inertial>\n"
    )


def _box_inertia(mass: float, size: Vec3) -> tuple[float, float, float]:
    x, y, z = size
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def _cyl_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    side = mass * (3 * radius * radius + length * length) / 12
    return (side, side, mass * radius * radius / 2)


def _geometry_block(tag: str, xyz: Vec3, rpy: Vec3, geom: str, rgba: str | None = None) -> str:
    material = (
        f'<material name="c{rgba.replace(" ", "_")}"><color rgba="{rgba}"/></material>'
        if rgba
        else ""
    )
    return (
        f'    <{tag}><origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>'
        f"<geometry>{geom}</geometry>{material}</{tag}>\n"
    )


def _link(name: str, body: str = "") -> str:
    return f'  <link name="{name}">\n{body}  </link>\n'


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: Vec3,
    rpy: Vec3 = (0, 0, 0),
    axis: Vec3 | None = None,
    limits: tuple[float, float, float, float] | None = None,
) -> str:
    s = f'  <joint name="{name}" type="{kind}">\n'
    s += f'    <parent link="{parent}"/><child link="{child}"/>\n'
    s += f'    <origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>\n'
    if axis is not None:
        s += f'    <axis xyz="{_xyz(axis)}"/>\n'
    if limits is not None:
        lo, hi, effort, vel = limits
        s += (
            f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{_f(effort)}" '
            f'velocity="{_f(vel)}"/>\n    <dynamics damping="0.05" friction="0"/>\n'
        )
    return s + "  </joint>\n"


def _arm_body() -> str:
    """Links and joints of the arm, from ``link0`` to ``flange``."""
    grey, blue = "0.75 0.77 0.8 1", "0.25 0.45 0.75 1"
    out = _link(
        "link0",
        _inertial(ARM_BASE_MASS, (0, 0, 0.05), *_cyl_inertia(ARM_BASE_MASS, 0.08, 0.1))
        + _geometry_block("visual", (0, 0, 0.06), (0, 0, 0),
                          '<cylinder radius="0.08" length="0.12"/>', grey)
        + _geometry_block("collision", (0, 0, 0.06), (0, 0, 0),
                          '<cylinder radius="0.08" length="0.12"/>'),
    )
    parent = "link0"
    for i, j in enumerate(ARM_JOINTS, start=1):
        (cxyz, crpy, radius, length) = j.shape
        geom = f'<cylinder radius="{_f(radius)}" length="{_f(length)}"/>'
        body = (
            _inertial(j.link_mass, j.link_com, *_cyl_inertia(j.link_mass, radius, length))
            + _geometry_block("visual", cxyz, crpy, geom, blue if i % 2 else grey)
            + _geometry_block("collision", cxyz, crpy, geom)
        )
        child = f"link{i}"
        out += _link(child, body)
        out += _joint(j.name, "revolute", parent, child, j.origin, axis=j.axis,
                      limits=(-2 * math.pi, 2 * math.pi, j.effort, j.velocity))
        parent = child
    flange_geom = '<cylinder radius="0.032" length="0.01"/>'
    out += _link(
        "flange",
        _inertial(0.05, (0, 0, 0), 1e-5, 1e-5, 1e-5)
        + _geometry_block("visual", (0, 0.005, 0), (math.pi / 2, 0, 0), flange_geom, grey),
    )
    out += _joint("flange_fixed", "fixed", parent, "flange", FLANGE_OFFSET)
    return out


def _phalanges(prefix: str, parent: str, origin: Vec3, rpy: Vec3, effort: float,
               colour: str) -> str:
    """Three flexion joints and links of one finger, starting at ``origin``."""
    out = ""
    for k, (name, length, mass, (lo, hi)) in enumerate(
        zip(FLEX_NAMES, PHALANX_LENGTH, PHALANX_MASS, FLEX_LIMITS, strict=False)
    ):
        child = f"{prefix}_{name}"
        size = (PAD_THICKNESS, PAD_WIDTH, length)
        centre = (0.0, 0.0, -length / 2)
        geom = f'<box size="{_xyz(size)}"/>'
        body = (
            _inertial(mass, centre, *_box_inertia(mass, size))
            + _geometry_block("visual", centre, (0, 0, 0), geom, colour)
            + _geometry_block("collision", centre, (0, 0, 0), geom)
        )
        out += _link(child, body)
        joint_xyz = origin if k == 0 else (0.0, 0.0, -PHALANX_LENGTH[k - 1])
        joint_rpy = rpy if k == 0 else (0.0, 0.0, 0.0)
        out += _joint(f"{child}_joint", "revolute", parent, child, joint_xyz, joint_rpy,
                      axis=(0, 1, 0), limits=(lo, hi, effort, FINGER_VELOCITY))
        parent = child
    return out


def _hand_body(with_fingers: bool = True) -> str:
    """Links and joints of the hand, rooted at ``palm``."""
    dark, pad = "0.2 0.2 0.22 1", "0.35 0.35 0.38 1"
    px, py, pz = PALM_SIZE
    palm_geom = f'<box size="{_xyz(PALM_SIZE)}"/>'
    out = _link(
        "palm",
        _inertial(PALM_MASS, (0, 0, -pz / 2), *_box_inertia(PALM_MASS, PALM_SIZE))
        + _geometry_block("visual", (0, 0, -pz / 2), (0, 0, 0), palm_geom, dark)
        + _geometry_block("collision", (0, 0, -pz / 2), (0, 0, 0), palm_geom),
    )
    # The grasp centre: a massless frame on the palm (no inertia, no shapes).
    # (A link with no inertial element would get PyBullet's default 1 kg.)
    out += _link("grasp_centre", _inertial(1e-4, (0, 0, 0), 1e-9, 1e-9, 1e-9))
    out += _joint("grasp_centre_fixed", "fixed", "palm", "grasp_centre",
                  (0.0, 0.0, -GRASP_CENTRE_DEPTH))
    if not with_fingers:
        return out
    knuckle = (KNUCKLE_LENGTH, 0.014, 0.014)
    for name, sign in (("f1", 1.0), ("f2", -1.0)):
        spread = f"{name}_knuckle"
        geom = f'<box size="{_xyz(knuckle)}"/>'
        centre = (KNUCKLE_LENGTH / 2, 0.0, -0.007)
        out += _link(
            spread,
            _inertial(0.03, centre, *_box_inertia(0.03, knuckle))
            + _geometry_block("visual", centre, (0, 0, 0), geom, pad),
        )
        out += _joint(f"{name}_spread_joint", "revolute", "palm", spread,
                      (0.0, sign * FINGER_ROOT_Y, -pz), axis=(0, 0, 1),
                      limits=(*SPREAD_LIMITS, SPREAD_EFFORT, FINGER_VELOCITY))
        out += _phalanges(name, spread, (KNUCKLE_LENGTH, 0.0, -0.014), (0, 0, 0),
                          FINGER_EFFORT, pad)
    # The thumb's frame is turned half a turn about z so that its local +x
    # points outward (world -x) like the fingers'.
    out += _phalanges("thumb", "palm", (THUMB_ROOT_X, 0.0, -pz - 0.014), (0, 0, math.pi),
                      THUMB_EFFORT, pad)
    return out


def arm_urdf() -> str:
    """The arm alone (base ``link0`` to ``flange``)."""
    return f'<?xml version="1.0"?>\n<robot name="rb5_850_arm">\n{_arm_body()}</robot>\n'


def hand_urdf() -> str:
    """The 11-DOF hand alone, rooted at ``palm``."""
    return f'<?xml version="1.0"?>\n<robot name="three_finger_hand">\n{_hand_body()}</robot>\n'


def robot_urdf(with_fingers: bool = True) -> str:
    """Arm and hand in one model, flange and palm joined by a fixed joint.

    Parameters
    ----------
    with_fingers : bool
        ``False`` leaves the fingers out: the kinematic twin used for inverse
        kinematics needs only the chain to the grasp centre.
    """
    body = _arm_body() + _hand_body(with_fingers)
    body += _joint("flange_palm_fixed", "fixed", "flange", "palm", (0, 0, 0),
                   FLANGE_TO_PALM_RPY)
    name = "telegrasp_robot" if with_fingers else "telegrasp_robot_kinematic"
    return f'<?xml version="1.0"?>\n<robot name={quoteattr(name)}>\n{body}</robot>\n'


@dataclass(frozen=True, slots=True)
class ModelPaths:
    """Where :func:`write_models` put the generated files."""

    arm: Path
    hand: Path
    robot: Path
    kinematic: Path


def write_models(folder: Path | None = None) -> ModelPaths:
    """Write the URDFs (only when their content changed) and return their paths.

    Parameters
    ----------
    folder : Path, optional
        Target folder; by default a per-content folder under the system
        temporary directory, so concurrent processes never see a half-written
        file of another version.
    """
    texts = {
        "arm": arm_urdf(),
        "hand": hand_urdf(),
        "robot": robot_urdf(True),
        "kinematic": robot_urdf(False),
    }
    if folder is None:
        digest = hashlib.sha256("".join(texts.values()).encode()).hexdigest()[:12]
        folder = Path(tempfile.gettempdir()) / f"telegrasp-urdf-{digest}"
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, text in texts.items():
        paths[name] = _write_once(folder / f"{name}.urdf", text)
    return ModelPaths(**paths)


def _write_once(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` unless it holds that already; returns ``path``.

    Atomic: the text goes to a temporary file of its own in the same folder (unique to
    this call, so two processes writing the same model at once never share one), which
    then replaces ``path``, so a reader sees the old or the new file, never half of one.
    """
    if path.exists() and path.read_text() == text:
        return path
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the model from other readers
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_mesh(vertices: Sequence[Sequence[float]], indices: Sequence[int],
               folder: Path | None = None) -> Path:
    """Write a triangle mesh as a Wavefront OBJ file (once per content); returns its path.

    A visual shape must come from a file: PyBullet's EGL renderer, which draws the
    camera stream and the depth camera, cannot read a mesh given inline as vertices
    and indices ("issue extracting mesh from COLLADA/STL file") and draws nothing, so
    such an object was missing from the video.  ``indices`` are 0-based triangles.
    """
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}"
              for a, b, c in zip(indices[0::3], indices[1::3], indices[2::3], strict=True)]
    text = "\n".join(lines) + "\n"
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = folder or Path(tempfile.gettempdir()) / "telegrasp-meshes"
    folder.mkdir(parents=True, exist_ok=True)
    return _write_once(folder / f"mesh-{digest}.obj", text)
