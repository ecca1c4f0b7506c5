"""The MJCF of the folding scene: gym-aloha's bimanual ViperX, a tiled table and a flexcomp cloth.

Layout (metres, world frame): the table top is the plane z = 0; the arms' bases stand at x = -0.469 (left)
and x = +0.469 (right), y = 0.5, facing each other; the cloth lies flat around (0, 0.5). Cameras: `top`
(looking straight down, image up = +y) and one on each wrist (gym-aloha's `left_wrist`, `right_wrist`).

Why the table is tiles: MuJoCo caps contacts at 50 per body-flex pair, so one table body under a cloth of
64+ vertices lets vertices sink; small static tiles, each its own body, keep every vertex supported.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from importlib.resources import files
from pathlib import Path

import numpy as np

from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import Garment
from hgdagger.scene.grasp import LAYERS, grasp_name
from hgdagger.scene.meshes import decimated

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
FINGER_RANGE = (0.021, 0.057)  # m, left finger slide; the right finger mirrors it
# The point between the finger pads, 8 mm short of the tips, in the gripper_link frame (from the meshes).
PINCH_OFFSET = (0.146, 0.0, 0.0)
TABLE_HALF = (0.6, 0.38)  # m, half extent in x and y around (0, TABLE_Y)
TABLE_Y = 0.6
TILE = 0.1  # m, tile edge
# Deep tiles: a vertex pressed below the top is pushed back up, never out through a thin slab's bottom.
TILE_DEPTH = 0.1
# Each tile reaches this far over its neighbours. Edge to edge, a vertex whose centre went below the top at a
# seam was pushed sideways by both tiles and held there: a crumple drop left 1-11 vertices of every towel so
# (docs/scene.md). Overlapping, a tile whose top is nearer than its sides pushes it back up.
TILE_OVERLAP = 0.01
# A vertex pressed deeper than that into a seam can slip down between the tiles (a skirt vertex did, 3 mm from
# a seam, and fell for 14 s); a plane this far below the top catches it.
CATCH_DEPTH = 0.01
CLOTH_CENTER = (0.0, 0.5)
CLOTH_HEIGHT = 0.006  # m, vertex centres above the table when flat (about the contact radius)
CLOTH_RADIUS = 0.005  # m, vertex contact radius
# Actuator gains as gym-aloha ships them for joint-position control.
_GAINS = {"waist": 800, "shoulder": 1600, "elbow": 800, "forearm_roll": 10, "wrist_angle": 50, "wrist_rotate": 20}
_FORCES = {"waist": 150, "shoulder": 300, "elbow": 100, "forearm_roll": 100}
# N m s/rad on the two big joints, which gym-aloha ships undamped; implicitfast integrates it implicitly. At the
# 10 ms step, an arm carrying a stacked pinch of cloth could start a shoulder-elbow oscillation that flips sign
# every step and blows the simulation up (3 in 50 shirt or pants episodes). 0.5 stopped each one seen, from
# the state it began in; 1.0 leaves a towel policy's success as it was (docs/scene.md). The wrist rotation
# (gain 20) of a free arm approaching over the cloth could run away the same way as its contacts jumped (a
# skirt episode); 0.03 stopped it from 0.2 s before (0.1 too, but pants folded 0 of 10 seeds with it, 3 without).
_DAMPING = {"shoulder": 1.0, "elbow": 1.0, "wrist_rotate": 0.03}


def aloha_assets() -> Path:
    """The folder of gym-aloha's ViperX meshes and MJCF."""
    return Path(str(files("gym_aloha") / "assets"))


def _arm_body(side: str) -> ET.Element:
    """The arm's body tree: each mesh geom split into a hidden collision geom and a decimated visual one,
    a wrist camera that looks along the fingers, and the pinch site the grasp model measures from."""
    root = ET.parse(aloha_assets() / f"vx300s_{side}.xml").getroot()
    body = root.find("body")
    assert body is not None
    gripper = body.find(f".//body[@name='vx300s_{side}/gripper_link']")
    assert gripper is not None
    for camera in gripper.findall("camera"):
        gripper.remove(camera)
    # Mounted above the gripper, looking forward along +x and 45 degrees down, image up = gripper +z.
    ET.SubElement(gripper, "camera", name=f"{side}_wrist", pos="0.0 0 0.10", fovy="75",
                  xyaxes="0 -1 0 0.707 0 0.707")
    ET.SubElement(gripper, "site", name=f"{side}_pinch", pos=" ".join(map(str, PINCH_OFFSET)), size="0.004",
                  rgba="1 0.8 0 0", group="4")
    for joint in body.iter("joint"):
        short = joint.get("name", "").rsplit("/", 1)[-1]
        if short in _DAMPING:
            joint.set("damping", str(_DAMPING[short]))
    for parent in body.iter("body"):
        for geom in list(parent.findall("geom")):
            if geom.get("type") != "mesh":
                continue
            mesh = geom.get("mesh", "")
            visual = ET.Element("geom", {k: v for k, v in geom.attrib.items() if k in ("pos", "quat", "euler")})
            visual.set("type", "mesh")
            visual.set("mesh", f"{mesh}_visual")
            visual.set("contype", "0")
            visual.set("conaffinity", "0")
            visual.set("group", "2")
            visual.set("mass", "0")
            finger = "finger" in mesh
            visual.set("rgba", "0.75 0.75 0.78 1" if finger else "0.16 0.16 0.18 1")
            geom.set("group", "3")
            parent.append(visual)
    return body


def _assets(keep: float) -> ET.Element:
    asset = ET.Element("asset")
    deps = ET.parse(aloha_assets() / "vx300s_dependencies.xml").getroot().find("asset")
    assert deps is not None
    for mesh in deps.findall("mesh"):
        source = aloha_assets() / mesh.get("file", "")
        scale = mesh.get("scale", "1 1 1")
        ET.SubElement(asset, "mesh", name=mesh.get("name", ""), file=str(source), scale=scale)
        light = decimated(source, keep) if keep < 1.0 else source
        ET.SubElement(asset, "mesh", name=f"{mesh.get('name')}_visual", file=str(light), scale=scale)
    # A plain table: a texture costs ~0.8 ms per three views in software rendering.
    ET.SubElement(asset, "material", name="table", rgba="0.40 0.38 0.35 1", specular="0.1")
    return asset


def _table(world: ET.Element) -> None:
    hx, hy = TABLE_HALF
    ET.SubElement(world, "geom", name="table_top", type="box", size=f"{hx} {hy} 0.02",
                  pos=f"0 {TABLE_Y} -0.02", material="table", contype="0", conaffinity="0", group="1")
    ET.SubElement(world, "geom", name="table_catch", type="plane", size=f"{hx} {hy} 0.01",
                  pos=f"0 {TABLE_Y} {-CATCH_DEPTH}", group="3", friction="1 0.005 0.0001")
    nx, ny = round(2 * hx / TILE), round(2 * hy / TILE)
    xs = _tile_spans(-hx, hx, nx)
    ys = _tile_spans(TABLE_Y - hy, TABLE_Y + hy, ny)
    for i, (x0, x1) in enumerate(xs):
        for j, (y0, y1) in enumerate(ys):
            pos = f"{(x0 + x1) / 2:.4f} {(y0 + y1) / 2:.4f} {-TILE_DEPTH / 2}"
            tile = ET.SubElement(world, "body", name=f"tile_{i}_{j}", pos=pos)
            ET.SubElement(tile, "geom", type="box", size=f"{(x1 - x0) / 2:.4f} {(y1 - y0) / 2:.4f} {TILE_DEPTH / 2}",
                          group="3", friction="1 0.005 0.0001")


def _tile_spans(lo: float, hi: float, n: int) -> list[tuple[float, float]]:
    """`n` equal cells from `lo` to `hi`, each widened by TILE_OVERLAP on both sides within [lo, hi]."""
    edges = np.linspace(lo, hi, n + 1)
    return [(max(lo, a - TILE_OVERLAP), min(hi, b + TILE_OVERLAP)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _cloth(world: ET.Element, garment: Garment, scale: float) -> None:
    """An uncut lattice is MuJoCo's grid flexcomp; a cut or tapered one is a direct flexcomp with the same
    vertex numbering and triangulation (Garment.layout, Garment.triangles)."""
    cx, cy = CLOTH_CENTER[0] + garment.place[0], CLOTH_CENTER[1] + garment.place[1]
    common = {"name": "cloth", "dim": "2", "pos": f"{cx:g} {cy:g} {CLOTH_HEIGHT}", "radius": f"{CLOTH_RADIUS}",
              "mass": f"{garment.mass * scale * scale:.5f}", "rgba": " ".join(f"{c:g}" for c in garment.rgba)}
    if garment.full:
        nx, ny = garment.count
        sx, sy = (s * scale for s in garment.size)
        shape = {"type": "grid", "count": f"{nx} {ny} 1", "spacing": f"{sx / (nx - 1):.5f} {sy / (ny - 1):.5f} 0.01"}
    else:
        points = garment.layout() * scale
        shape = {"type": "direct", "point": " ".join(f"{x:.5f} {y:.5f} 0" for x, y in points),
                 "element": " ".join(str(v) for v in garment.triangles().ravel())}
    flex = ET.SubElement(world, "flexcomp", {**common, **shape})
    ET.SubElement(flex, "edge", equality="true", damping="0.002")
    ET.SubElement(flex, "contact", condim="3", friction=f"{garment.friction} 0.005 0.0001", solref="0.01 1",
                  solimp="0.95 0.99 0.0001", selfcollide="none")


def _actuators(root: ET.Element) -> None:
    act = ET.SubElement(root, "actuator")
    for side in ARMS:
        for joint in ARM_JOINTS:
            rng = "-3.14158 3.14158"
            attrs = {"joint": f"vx300s_{side}/{joint}", "kp": str(_GAINS[joint]), "ctrlrange": rng,
                     "name": f"{side}_{joint}"}
            if joint in _FORCES:
                attrs["forcerange"] = f"-{_FORCES[joint]} {_FORCES[joint]}"
            ET.SubElement(act, "position", attrs)
        lo, hi = FINGER_RANGE
        ET.SubElement(act, "position", joint=f"vx300s_{side}/left_finger", kp="200", ctrlrange=f"{lo} {hi}",
                      name=f"{side}_left_finger")
        ET.SubElement(act, "position", joint=f"vx300s_{side}/right_finger", kp="200", ctrlrange=f"-{hi} -{lo}",
                      name=f"{side}_right_finger")


def build_mjcf(config: SceneConfig, garment: Garment | None, scale: float = 1.0) -> str:
    """The scene's MJCF text. `garment=None` gives the arms and table only (the model IK solves on)."""
    root = ET.Element("mujoco", model="hgdagger_fold")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true", inertiafromgeom="auto",
                  inertiagrouprange="4 5")
    ET.SubElement(root, "option", timestep=f"{config.timestep}", integrator="implicitfast",
                  solver=config.solver, iterations=str(config.iterations), tolerance=f"{config.tolerance:g}",
                  cone="pyramidal")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0")
    ET.SubElement(visual, "global", offwidth=str(max(640, config.image_width)),
                  offheight=str(max(480, config.image_height)))
    ET.SubElement(visual, "headlight", ambient="0.45 0.45 0.45", diffuse="0.5 0.5 0.5", specular="0.1 0.1 0.1")
    ET.SubElement(visual, "map", znear="0.02")
    root.append(_assets(config.visual_keep))
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", directional="true", castshadow="false", diffuse="0.35 0.35 0.35",
                  pos="0 0 2", dir="0 0.3 -1")
    ET.SubElement(world, "camera", name="top", pos="0 0.56 0.72", xyaxes="1 0 0 0 1 0", fovy="58")
    _table(world)
    for side in ARMS:
        world.append(_arm_body(side))
    if garment is not None:
        _cloth(world, garment, scale)
        eq = ET.SubElement(root, "equality")
        for side in ARMS:
            for layer in range(LAYERS):
                # Retargeted at run time to a grasped vertex's body (see grasp.py); inactive until then.
                ET.SubElement(eq, "connect", name=grasp_name(side, layer), body1=f"vx300s_{side}/gripper_link",
                              body2="cloth_0", anchor=" ".join(map(str, PINCH_OFFSET)), active="false",
                              solref="0.01 1")
    contact = ET.SubElement(root, "contact")
    for side in ARMS:
        ET.SubElement(contact, "exclude", body1=f"vx300s_{side}", body2=f"vx300s_{side}/shoulder_link")
    _actuators(root)
    return ET.tostring(root, encoding="unicode")
