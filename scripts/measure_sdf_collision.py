"""The NRP model's collision geometry, measured from its files (issue 25; docs/physics.md "Contact").

Reads the SDF (`4_legs_model.sdf`) and the COLLADA meshes it names from a checkout of
stolu/DTU_Neurorobotics (`analog_cerebellum/NRP/feed_forward/fable_robot/fable_model/`), poses every
collision at joint 1 = +90 deg (legs down, the angle mjx_fable bakes in) and joint 2 = 0, and writes,
per collision element, in the frame of the mjx_fable body it belongs to (torso: the body's centre;
leg: the hip, +z up, the foot at -0.06 z):

(module: the joint-1 anchor, where mjx_fable's <leg>_module body is)
* the axis-aligned bounding box (centre, half sizes, m),
* the convex hull's volume over the box's (how much of the box the part fills),
* for a leg block, the swing angle beyond which its lowest corner reaches below the foot box.

and, with --hulls, each part's convex hull reduced to the fewest of its vertices that keep its support
function (the farthest reach in any direction, which is what decides a contact with the floor) within
--tolerance of the full hull's, the six axis extremes always kept (so the bounds are exact). Against a
plane a mesh touches with the vertices of its convex hull, so the hull is the contact the SDF's trimesh
gives in Gazebo; the reduction keeps the MJX collision cheap (docs/physics.md "Contact").

Nothing of the model is copied whole: the outputs are measured numbers (docs/fidelity/sdf_collision.json,
read by tests/test_robot.py) and a few dozen hull points per part (mjx_fable/models/sdf_hulls.json,
read by mjx_fable.robot for `robot.collision=sdf_hulls`).

    python scripts/measure_sdf_collision.py --model PATH/TO/fable_model --out docs/fidelity/sdf_collision.json \
        --hulls mjx_fable/models/sdf_hulls.json

Conventions (SDF 1.6): a pose is x y z roll pitch yaw with R = Rz(yaw) Ry(pitch) Rx(roll); link poses
here are in the model frame (frame=''), collision poses in their link's frame; a COLLADA geometry is
placed by the matrices of the nodes above its instance; `use_parent_model_frame` axes are model-frame.
"""

from __future__ import annotations

import argparse
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

COLLADA = "{http://www.collada.org/2005/11/COLLADASchema}"


def rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def pose_matrix(text: str | None) -> np.ndarray:
    t = np.eye(4)
    if text is None:
        return t
    x, y, z, r, p, w = (float(v) for v in text.split())
    t[:3, :3] = rot(r, p, w)
    t[:3, 3] = (x, y, z)
    return t


def axis_rotation(axis: np.ndarray, angle: float, point: np.ndarray) -> np.ndarray:
    """4x4 rotation by `angle` about the line through `point` along unit `axis` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = point - r @ point
    return t


def dae_vertices(path: Path) -> np.ndarray:
    """Every vertex of every geometry instanced in the visual scene, placed by its nodes' matrices."""
    root = ET.parse(path).getroot()
    geoms = {}
    for g in root.iter(COLLADA + "geometry"):
        arrays = [a for a in g.iter(COLLADA + "float_array") if "position" in a.get("id", "")]
        pts = np.concatenate([np.array(a.text.split(), float).reshape(-1, 3) for a in arrays])
        geoms[g.get("id")] = pts
    out = []

    def walk(node, parent):
        m = parent
        for child in node:
            if child.tag == COLLADA + "matrix":
                m = m @ np.array(child.text.split(), float).reshape(4, 4)
        for inst in node.findall(COLLADA + "instance_geometry"):
            pts = geoms[inst.get("url").lstrip("#")]
            out.append((np.c_[pts, np.ones(len(pts))] @ m.T)[:, :3])
        for sub in node.findall(COLLADA + "node"):
            walk(sub, m)

    for scene in root.iter(COLLADA + "visual_scene"):
        for node in scene.findall(COLLADA + "node"):
            walk(node, np.eye(4))
    return np.concatenate(out)


def box_vertices(size) -> np.ndarray:
    h = np.asarray(size, float) / 2
    return np.array([[sx * h[0], sy * h[1], sz * h[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])


def summarise(pts: np.ndarray) -> dict:
    lo, hi = pts.min(0), pts.max(0)
    box_volume = float(np.prod(hi - lo))
    try:
        hull = float(ConvexHull(pts).volume)
    except Exception:  # a flat or tiny element
        hull = float("nan")
    return {"centre_m": ((lo + hi) / 2).round(5).tolist(), "half_m": ((hi - lo) / 2).round(5).tolist(),
            "low_m": lo.round(5).tolist(), "high_m": hi.round(5).tolist(),
            "hull_over_box": round(hull / box_volume, 4) if box_volume > 0 else None, "n_vertices": int(len(pts))}


def below_foot_angle(block: np.ndarray, foot: np.ndarray) -> float | None:
    """The smallest |swing| (deg, about the hip's y axis) at which the block's lowest point is lower than
    the foot box's, or None within 90 deg."""
    for deg in np.arange(0.0, 90.01, 0.25):
        for sign in (1, -1):
            a = math.radians(sign * deg)
            r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
            if (block @ r.T)[:, 2].min() < (foot @ r.T)[:, 2].min() - 1e-6:
                return float(deg)
    return None


def reduce_hull(pts: np.ndarray, tolerance: float, n_dirs: int = 20000, seed: int = 0) -> tuple[np.ndarray, float]:
    """The fewest hull vertices (greedy) whose support function is within `tolerance` (m) of the full hull's
    over `n_dirs` directions drawn uniformly on the sphere; the six axis extremes are always kept. Returns
    (vertices, the largest support error left, m)."""
    v = pts[ConvexHull(pts).vertices]
    dirs = np.random.default_rng(seed).normal(size=(n_dirs, 3))  # uniform directions: normalised N(0, I)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    full = (v @ dirs.T).max(0)
    chosen = list(dict.fromkeys(int(np.argmax(v @ d)) for d in np.vstack([np.eye(3), -np.eye(3)])))
    while True:
        err = full - (v[chosen] @ dirs.T).max(0)
        k = int(np.argmax(err))
        if err[k] <= tolerance:
            return v[chosen], float(err[k])
        chosen.append(int(np.argmax(v @ dirs[k])))


def measure(model_dir: Path, tolerance: float = 1e-3) -> tuple[dict, dict]:
    """(the measurements, the reduced hulls) of the SDF in `model_dir`; see the module docstring."""
    sdf = ET.parse(model_dir / "4_legs_model.sdf").getroot().find("model")
    links = {ln.get("name"): ln for ln in sdf.findall("link")}
    joints = {j.get("name"): j for j in sdf.findall("joint")}
    link_pose = {name: pose_matrix(ln.findtext("pose")) for name, ln in links.items()}
    # Joint 1 of leg n at +90 deg: a rotation of its neck and top links about the joint's model-frame axis
    # through the joint's anchor (the child link's origin; the joint has no pose of its own).
    moved, anchor = {}, {}
    for n in range(1, 5):
        j = joints[f"leg{n}_joint_1"]
        axis = np.array(j.find("axis").findtext("xyz").split(), float)
        anchor[n] = link_pose[j.findtext("child")][:3, 3]
        t = axis_rotation(axis, math.radians(90.0), anchor[n])
        for part in (f"leg{n}_neck", f"leg{n}_top"):
            moved[part] = t
    body_origin = link_pose["b_body"][:3, 3]
    out = {"source": "stolu/DTU_Neurorobotics analog_cerebellum/NRP/feed_forward/fable_robot/fable_model/"
                     "4_legs_model.sdf + meshes/*.dae", "pose": "joint 1 = +90 deg (legs down), joint 2 = 0",
           "frames": "torso: the body's centre; module: the joint-1 anchor of leg N; leg: its hip (joint 2); "
                     "axes as the torso's (x along the body, z up)",
           "tolerance_m": tolerance, "links": {}}
    hulls = {"source": out["source"], "tolerance_m": tolerance, "frames": out["frames"], "parts": []}
    mesh_cache = {}
    for name, ln in links.items():
        world = moved.get(name, np.eye(4)) @ link_pose[name]
        n = int(name[3]) if name.startswith("leg") else None
        if name.endswith("_top"):
            origin, frame = (moved[name] @ link_pose[name])[:3, 3], "leg"
        elif name.endswith("_neck"):
            origin, frame = anchor[n], "module"
        else:
            origin, frame = body_origin, "torso"
        quadrant = None if n is None else [int(np.sign(anchor[n][0] - body_origin[0])),
                                           int(np.sign(anchor[n][1] - body_origin[1]))]
        parts = {}
        for col in ln.findall("collision"):
            geo = col.find("geometry")
            if geo.find("mesh") is not None:
                uri = geo.find("mesh").findtext("uri")
                file = model_dir / "meshes" / uri.rsplit("/", 1)[1]
                if file not in mesh_cache:
                    mesh_cache[file] = dae_vertices(file)
                local, kind = mesh_cache[file], "mesh " + file.name
            else:
                local, kind = box_vertices(geo.find("box").findtext("size").split()), "box"
            t = world @ pose_matrix(col.findtext("pose"))
            pts = (np.c_[local, np.ones(len(local))] @ t.T)[:, :3] - origin
            rec = {"geometry": kind, **summarise(pts)}
            if kind.startswith("mesh"):
                sub, err = reduce_hull(pts, tolerance)
                rec["reduced_vertices"], rec["reduced_support_error_m"] = int(len(sub)), round(err, 6)
                rec["reduced_hull_volume_ratio"] = round(float(ConvexHull(sub).volume / ConvexHull(pts).volume), 4)
                part_quadrant = quadrant
                if kind.endswith("base.dae"):  # a module base, lumped into the body: its corner by its centre
                    c = (pts.min(0) + pts.max(0)) / 2
                    part_quadrant = [int(np.sign(c[0])), int(np.sign(c[1]))]
                hulls["parts"].append({"name": col.get("name"), "mesh": file.name, "frame": frame,
                                       "quadrant": part_quadrant,
                                       "vertices_m": np.round(sub, 6).tolist()})
            rec["_pts"] = pts
            parts[col.get("name")] = rec
        out["links"][name] = {"frame": frame, "quadrant": quadrant, "collisions": parts}
    for n in range(1, 5):
        cols = out["links"][f"leg{n}_top"]["collisions"]
        block = cols[f"leg{n}_top_collision"]
        foot = cols[f"leg{n}_top_fixed_joint_lump__leg{n}_ee_link_collision_1"]["_pts"]
        block["below_foot_beyond_deg"] = below_foot_angle(block["_pts"], foot)
        box = box_vertices(2 * np.asarray(block["half_m"])) + np.asarray(block["centre_m"])
        block["its_bounding_box_below_foot_beyond_deg"] = below_foot_angle(box, foot)
    for ln in out["links"].values():
        for c in ln["collisions"].values():
            c.pop("_pts")
    return out, hulls


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, help="the fable_model folder (SDF + meshes/)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--hulls", type=Path, help="write the reduced hulls here")
    ap.add_argument("--tolerance", type=float, default=1e-3, help="support-function tolerance of the hulls, m")
    args = ap.parse_args()
    doc, hulls = measure(args.model, args.tolerance)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    if args.hulls:
        args.hulls.write_text(json.dumps(hulls, separators=(",", ":")) + "\n")
    for name, ln in doc["links"].items():
        for cname, c in ln["collisions"].items():
            extra = "".join(f" {k}={c[k]}" for k in ("reduced_vertices", "reduced_support_error_m",
                                                       "below_foot_beyond_deg",
                                                       "its_bounding_box_below_foot_beyond_deg") if k in c)
            print(f"{name:10s} {cname[-34:]:34s} {c['geometry']:20s} centre {c['centre_m']} half {c['half_m']} "
                  f"hull/box {c['hull_over_box']}{extra}")


if __name__ == "__main__":
    main()
