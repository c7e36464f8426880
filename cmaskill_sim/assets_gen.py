"""Writes the URDFs in ``assets/urdf/`` from the geometry in REFERENCE.md (run: ``python -m
cmaskill_sim.assets_gen``). The written files are committed; a test checks they match this script.

All parts are compounds of boxes and cylinders: PyBullet cannot collide two moving concave meshes, and
primitives keep contacts stable and TinyRenderer fast. Lengths in metres, masses in kg.

Centres of mass sit at the link origins: PyBullet reports and sets base poses, and reads constraint
pivots, in the centre-of-mass frame, so this keeps every pose in the part's own frame.

Friction: PyBullet multiplies the two bodies' lateral coefficients, so the per-body values below are
chosen for the products the original uses: part-part 0.15 (sqrt 0.15 = 0.387 each), part-table
0.10 (0.258 for the table), finger pad-part 0.387 (pads 1.0).
"""

from __future__ import annotations

import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

# ---- geometry (REFERENCE.md, FurnitureBench one_leg) ---------------------------------------------
TOP_SIZE = 0.1625  # footprint (square)
TOP_HEIGHT = 0.03125
TOP_FLOOR = 0.00625  # floor plate thickness
TOP_RIM = 0.00625  # rim wall width
TOP_MASS = 0.151
HOLE_OFFSET = 0.05625  # sleeves at (+-, +-) from the top's centre
SLEEVE_HEIGHT = 0.025  # floor top to rim (= TOP_HEIGHT - TOP_FLOOR)
SLEEVE_OUTER_R = 0.0162
BORE_R = 0.0125
SLEEVE_SEGMENTS = 8  # the bore is a ring of boxes (an octagon with apothem BORE_R)

LEG_BODY = 0.030  # square section
LEG_BODY_LEN = 0.0625
STUD_LEN = 0.025
STUD_R = 0.010
LEG_MASS = 0.0231
# Leg frame origin = centre of the square body, +z toward the body end, stud along -z.
STUD_CENTER_Z = -(LEG_BODY_LEN / 2 + STUD_LEN / 2)
# Collision clearance at the assembled pose: the stud's collision cylinder is this much shorter at the
# tip and the sleeve ring's collision this much lower at the rim, so a seated leg touches neither
# (contact margins would otherwise hold it ~1 mm proud); the coupling holds it instead.
SEAT_CLEARANCE = 0.0015

FIXTURE_HEIGHT = 0.03
FIXTURE_THICK = 0.02
FIXTURE_FRONT = (0.6815, 0.0, 0.35)  # centre x, centre y, length along y
FIXTURE_SIDE = (0.6065, 0.175, 0.17)  # centre x, +-centre y, length along x

PART_FRICTION = 0.387
TABLE_FRICTION = 0.258
PAD_FRICTION = 1.0

COLORS = {
    "table_top": "0.20 0.45 0.85 1",  # blue
    "leg_0": "0.95 0.50 0.10 1",  # orange: the leg to assemble
    "leg_1": "0.85 0.20 0.65 1",  # magenta
    "leg_2": "0.95 0.85 0.15 1",  # yellow
    "leg_3": "0.55 0.30 0.85 1",  # purple
    "fixture": "0.25 0.25 0.28 1",
    "table": "0.72 0.62 0.48 1",
    "bore": "0.05 0.05 0.08 1",
}

# Finger pad (box) in the finger link frame: the inner face is the plane y = 0 of the left finger at
# joint position 0; the pad covers the last PAD_LEN of the finger toward the tip.
FINGER_LEN = 0.054
PAD_HALF_X = 0.0105
PAD_THICK = 0.010
PAD_LEN = 0.024
FINGER_BODY_OUTER = 0.022
EE_OFFSET = 0.1034  # end-effector frame beyond panda_hand (FurnitureBench)


def _fmt(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _mat_name(rgba: str) -> str:
    # Stable across processes (str hash is salted), one name per colour.
    return "rgba_" + rgba.replace(" ", "_").replace(".", "p")


def _box(parent: ET.Element, tag: str, xyz, size, rgba: str | None = None, rpy=(0, 0, 0)) -> None:
    el = ET.SubElement(parent, tag)
    ET.SubElement(el, "origin", xyz=_fmt(*xyz), rpy=_fmt(*rpy))
    geo = ET.SubElement(el, "geometry")
    ET.SubElement(geo, "box", size=_fmt(*size))
    if rgba is not None:
        mat = ET.SubElement(el, "material", name=_mat_name(rgba))
        ET.SubElement(mat, "color", rgba=rgba)


def _cyl(parent: ET.Element, tag: str, xyz, radius: float, length: float, rgba: str | None = None) -> None:
    el = ET.SubElement(parent, tag)
    ET.SubElement(el, "origin", xyz=_fmt(*xyz), rpy="0 0 0")
    geo = ET.SubElement(el, "geometry")
    ET.SubElement(geo, "cylinder", radius=_fmt(radius), length=_fmt(length))
    if rgba is not None:
        mat = ET.SubElement(el, "material", name=_mat_name(rgba))
        ET.SubElement(mat, "color", rgba=rgba)


def _link(robot: ET.Element, name: str, mass: float, inertia, com=(0, 0, 0), friction: float | None = None):
    link = ET.SubElement(robot, "link", name=name)
    if friction is not None:
        contact = ET.SubElement(link, "contact")
        ET.SubElement(contact, "lateral_friction", value=_fmt(friction))
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_fmt(*com), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=_fmt(mass))
    ixx, iyy, izz = inertia
    ET.SubElement(inertial, "inertia", ixx=_fmt(ixx), ixy="0", ixz="0", iyy=_fmt(iyy), iyz="0", izz=_fmt(izz))
    return link


def _write(robot: ET.Element, path: Path) -> None:
    ET.indent(robot, space="  ")
    path.parent.mkdir(parents=True, exist_ok=True)
    text = ET.tostring(robot, encoding="unicode")
    path.write_text('<?xml version="1.0"?>\n<!-- generated by cmaskill_sim/assets_gen.py -->\n' + text + "\n")


def table_top() -> ET.Element:
    """Open box lying open side up: floor plate, rim, 4 blind sleeves (rings of boxes)."""
    robot = ET.Element("robot", name="table_top")
    s, h = TOP_SIZE, TOP_HEIGHT
    m = TOP_MASS
    link = _link(
        robot,
        "base",
        m,
        (m / 12 * (s * s + h * h), m / 12 * (s * s + h * h), m / 6 * s * s),
        (0, 0, 0),
        PART_FRICTION,
    )
    color = COLORS["table_top"]
    floor_z = -h / 2 + TOP_FLOOR / 2
    for tag in ("visual", "collision"):
        _box(link, tag, (0, 0, floor_z), (s, s, TOP_FLOOR), color if tag == "visual" else None)
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            # The rim stands on the floor plate (not beside it): only the plate touches the table,
            # which keeps the top's resting contact to 4 points.
            rim_h = h - TOP_FLOOR
            xyz = (sx * (s - TOP_RIM) / 2, sy * (s - TOP_RIM) / 2, TOP_FLOOR / 2)
            size = (TOP_RIM, s, rim_h) if sx else (s, TOP_RIM, rim_h)
            _box(link, tag, xyz, size, color if tag == "visual" else None)
    sleeve_z = -h / 2 + TOP_FLOOR + SLEEVE_HEIGHT / 2
    wall = SLEEVE_OUTER_R - BORE_R
    tangential = 2 * SLEEVE_OUTER_R * math.tan(math.pi / SLEEVE_SEGMENTS)
    for hx in (HOLE_OFFSET, -HOLE_OFFSET):
        for hy in (HOLE_OFFSET, -HOLE_OFFSET):
            for k in range(SLEEVE_SEGMENTS):
                a = 2 * math.pi * k / SLEEVE_SEGMENTS
                rc = BORE_R + wall / 2
                _box(
                    link,
                    "collision",
                    (hx + rc * math.cos(a), hy + rc * math.sin(a), sleeve_z - SEAT_CLEARANCE / 2),
                    (wall, tangential, SLEEVE_HEIGHT - SEAT_CLEARANCE),
                    rpy=(0, 0, a),
                )
            # Visuals: a solid sleeve plus a dark disc at the rim showing the bore (cheap to render).
            _cyl(link, "visual", (hx, hy, sleeve_z), SLEEVE_OUTER_R, SLEEVE_HEIGHT, "0.30 0.55 0.95 1")
            _cyl(link, "visual", (hx, hy, h / 2 + 0.0003), BORE_R, 0.0006, COLORS["bore"])
    return robot


def leg(name: str) -> ET.Element:
    """Square body plus a cylindrical stud along -z; origin at the body's centre."""
    robot = ET.Element("robot", name=name)
    m, a, L = LEG_MASS, LEG_BODY, LEG_BODY_LEN + STUD_LEN
    link = _link(
        robot,
        "base",
        m,
        (m / 12 * (a * a + L * L), m / 12 * (a * a + L * L), m / 6 * a * a),
        (0, 0, 0),
        PART_FRICTION,
    )
    for tag in ("visual", "collision"):
        rgba = COLORS[name] if tag == "visual" else None
        _box(link, tag, (0, 0, 0), (a, a, LEG_BODY_LEN), rgba)
        if tag == "visual":
            _cyl(link, tag, (0, 0, STUD_CENTER_Z), STUD_R, STUD_LEN, "0.6 0.6 0.6 1")
        else:
            _cyl(link, tag, (0, 0, STUD_CENTER_Z + SEAT_CLEARANCE / 2), STUD_R, STUD_LEN - SEAT_CLEARANCE)
    return robot


def fixture() -> ET.Element:
    """U of three fixed walls, open toward the robot; frame = robot base frame (load at the origin)."""
    robot = ET.Element("robot", name="fixture")
    link = _link(robot, "base", 0.0, (0, 0, 0), friction=TABLE_FRICTION)
    z = FIXTURE_HEIGHT / 2
    fx, fy, flen = FIXTURE_FRONT
    sx, sy, slen = FIXTURE_SIDE
    for tag in ("visual", "collision"):
        rgba = COLORS["fixture"] if tag == "visual" else None
        _box(link, tag, (fx, fy, z), (FIXTURE_THICK, flen, FIXTURE_HEIGHT), rgba)
        _box(link, tag, (sx, sy, z), (slen, FIXTURE_THICK, FIXTURE_HEIGHT), rgba)
        _box(link, tag, (sx, -sy, z), (slen, FIXTURE_THICK, FIXTURE_HEIGHT), rgba)
    return robot


def workspace_table() -> ET.Element:
    """The workspace table: its surface is the plane z = 0 of the robot base frame (no visual)."""
    robot = ET.Element("robot", name="workspace_table")
    link = _link(robot, "base", 0.0, (0, 0, 0), friction=TABLE_FRICTION)
    # Collision only: cameras paint the table colour where nothing else is drawn (much cheaper for
    # TinyRenderer than rasterising a surface that covers most of every image).
    _box(link, "collision", (0.35, 0.0, -0.025), (1.3, 1.4, 0.05))
    # PyBullet draws the collision shape of a link that has no visual: give it a speck out of sight.
    _box(link, "visual", (0.35, 0.0, -0.5), (0.001, 0.001, 0.001), COLORS["table"])
    return robot


def panda(src: Path) -> ET.Element:
    """pybullet_data's Panda with its collision meshes as visuals (TinyRenderer ~7x faster), box
    finger pads (flat faces for tactile binning and stable grasps) and the grasp-target link moved to
    the FurnitureBench end-effector offset."""
    robot = ET.parse(src).getroot()
    dark = "0.15 0.15 0.17 1"
    for link in robot.findall("link"):
        name = link.get("name", "")
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is not None:
                mesh.set("filename", mesh.get("filename", "").replace("meshes/visual/", "meshes/collision/"))
            if name == "panda_hand":
                for mat in vis.findall("material"):
                    vis.remove(mat)
                mat = ET.SubElement(vis, "material", name="panda_dark")
                ET.SubElement(mat, "color", rgba=dark)
        if name in ("panda_leftfinger", "panda_rightfinger"):
            sign = 1.0 if name == "panda_leftfinger" else -1.0
            for tag in ("visual", "collision"):
                for el in link.findall(tag):
                    link.remove(el)
            contact = link.find("contact")
            if contact is not None:
                # Spinning friction keeps a held leg turning WITH the jaws during the screw twist.
                for el in contact:
                    if el.tag == "lateral_friction":
                        el.set("value", _fmt(PAD_FRICTION))
            pad_y = sign * PAD_THICK / 2
            body_y = sign * (PAD_THICK + FINGER_BODY_OUTER) / 2
            pad_z = FINGER_LEN - PAD_LEN / 2
            for tag in ("visual", "collision"):
                rgba_pad = "0.10 0.10 0.10 1" if tag == "visual" else None
                rgba_body = "0.55 0.55 0.58 1" if tag == "visual" else None
                _box(link, tag, (0, pad_y, pad_z), (2 * PAD_HALF_X, PAD_THICK, PAD_LEN), rgba_pad)
                _box(
                    link,
                    tag,
                    (0, body_y, (FINGER_LEN - PAD_LEN) / 2),
                    (2 * PAD_HALF_X, FINGER_BODY_OUTER - PAD_THICK, FINGER_LEN - PAD_LEN),
                    rgba_body,
                )
    for joint in robot.findall("joint"):
        if joint.get("name") == "panda_grasptarget_hand":
            joint.find("origin").set("xyz", _fmt(0, 0, EE_OFFSET))
        if joint.get("name") == "panda_finger_joint2":
            mimic = joint.find("mimic")
            if mimic is not None:  # PyBullet ignores it; the env couples the fingers with a gear
                joint.remove(mimic)
    return robot


def main(out: Path | None = None) -> Path:
    """Write every URDF under ``out`` (default: the repository's assets/urdf) and return the folder."""
    import pybullet_data

    if out is None:
        out = Path(__file__).resolve().parent.parent / "assets" / "urdf"
    out.mkdir(parents=True, exist_ok=True)
    _write(table_top(), out / "table_top.urdf")
    for i in range(4):
        _write(leg(f"leg_{i}"), out / f"leg_{i}.urdf")
    _write(fixture(), out / "fixture.urdf")
    _write(workspace_table(), out / "workspace_table.urdf")
    src = Path(pybullet_data.getDataPath()) / "franka_panda"
    dst = out / "panda"
    (dst / "meshes" / "collision").mkdir(parents=True, exist_ok=True)
    for f in sorted((src / "meshes" / "collision").glob("*")):
        if f.name not in ("finger.obj",):
            shutil.copyfile(f, dst / "meshes" / "collision" / f.name)
    shutil.copyfile(src / "LICENSE.txt", dst / "LICENSE.txt")
    _write(panda(src / "panda.urdf"), dst / "panda.urdf")
    return out


if __name__ == "__main__":
    print(main())
