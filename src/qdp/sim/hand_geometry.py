"""The robot hand's surface as plain arrays, for point-cloud code that must not import MuJoCo.

:mod:`qdp.perception` draws the gripper in its synthetic clouds but sits beside ``sim``, not
above it, so the hand reaches it as data: :func:`hand_meshes` reads the hand and finger visual
meshes from the simulator's MuJoCo model (robot at its home pose, fingers closed) and returns
them in the tool-centre (TCP site) frame; :func:`write_hand_file` stores them as the ``.npz``
that :mod:`qdp.perception.hand` reads (``$QDP_CACHE/hand/<robot>_hand.npz``). The file is derived
from third-party meshes, so it is made on each machine from the installed package, never
committed; :func:`ensure_hand_file` makes it when it is missing (``scripts/setup.sh`` and the
``qdp`` command call it), and a test keeps perception's reading equal to a fresh export.

Make it by hand (e.g. after changing the robot description, or for another ``$QDP_CACHE``)::

    python -m qdp.sim.hand_geometry            # writes $QDP_CACHE/hand/panda_hand.npz
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import mujoco
import numpy as np

from qdp.common.files import write_bytes_atomic
from qdp.common.cache import hand_file
from qdp.sim.core import AssemblySim, SimConfig

COMPONENTS = ("hand", "left", "right")
"""The hand's rigid pieces, in the order clouds sample them: palm, left finger, right finger."""



def _mesh_arrays(model, geom: int) -> tuple[np.ndarray, np.ndarray]:
    mid = model.geom_dataid[geom]
    va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
    fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
    return model.mesh_vert[va:va + vn].astype(np.float64), model.mesh_face[fa:fa + fn].astype(np.int64)


def hand_meshes(robot: str = "panda") -> dict[str, np.ndarray]:
    """The hand's visual meshes in the TCP frame, fingers closed.

    Returns ``{"<c>_vertices": (V, 3) float64 m, "<c>_faces": (F, 3) int64}`` for each ``c`` of
    :data:`COMPONENTS` (a piece made of several MuJoCo meshes is their concatenation, in geom
    order), plus ``"left_axis"``, ``"right_axis"``: ``(3,)`` float64 opening direction of each
    finger's slide joint (a finger at opening ``w`` sits ``w / 2`` along it).
    """
    sim = AssemblySim(SimConfig(furniture="one_leg", robot=robot))
    if sim.robot.width_table is not None:
        return _linkage_hand_meshes(sim)
    m, d = sim.model, sim.data
    mujoco.mj_resetData(m, d)
    d.qpos[sim.arm_qpos] = sim.robot.home_qpos
    d.qpos[sim.finger_qpos] = 0.0
    mujoco.mj_kinematics(m, d)
    Rt = d.site_xmat[sim.tcp_site].reshape(3, 3)
    pt = d.site_xpos[sim.tcp_site]

    def in_tcp(geom):
        V, F = _mesh_arrays(m, geom)
        Rg, pg = d.geom_xmat[geom].reshape(3, 3), d.geom_xpos[geom]
        return ((V @ Rg.T + pg) - pt) @ Rt, F  # mesh -> world -> TCP frame

    def visual_mesh_geoms(body):
        b = m.body(body).id
        return [g for g in range(m.ngeom) if m.geom_bodyid[g] == b and m.geom_group[g] <= 2
                and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]

    hand = [g for g in visual_mesh_geoms("panda_link7") if "hand" in m.mesh(m.geom_dataid[g]).name]
    if not hand:
        raise RuntimeError("no visual hand mesh found on panda_link7 in the robot description")
    out: dict[str, np.ndarray] = {}
    for name, geoms in zip(COMPONENTS, (hand, visual_mesh_geoms("panda_leftfinger"),
                                        visual_mesh_geoms("panda_rightfinger"))):
        meshes = [in_tcp(g) for g in geoms]
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
        out[f"{name}_vertices"] = np.concatenate([v for v, _ in meshes])
        out[f"{name}_faces"] = np.concatenate([f + o for (_, f), o in zip(meshes, offsets)])
    for side, joint in zip(("left", "right"), sim.robot.finger_joints):
        out[f"{side}_axis"] = (d.xaxis[m.joint(joint).id] @ Rt).astype(np.float64)
    return out


LINKAGE_HAND_WIDTH = 0.030
"""m: a linkage gripper's knuckles are drawn with the hand at this opening (a held leg's)."""
OFFSET_STEP = 0.001  # m between the openings of a linkage gripper's finger-offset table


def _box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box's 8 corners and 12 triangles in its own frame."""
    V = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64) * half
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return V, F


def _linkage_hand_meshes(sim: AssemblySim) -> dict[str, np.ndarray]:
    """:func:`hand_meshes` of a linkage gripper (the Robotiq 2F-85): the fingers (the bodies
    carrying the pads, which a parallelogram linkage translates without turning) closed, with
    ``finger_offsets (K, 2, 3)``: their translation from there at openings ``k * opening_step``
    (``opening_step ()``), and the rest of the gripper (palm, knuckles) in the hand, posed at a
    :data:`LINKAGE_HAND_WIDTH` opening -- the knuckles turn about the palm, so at other openings
    they stand up to a few centimetres from where they are drawn."""
    m, d, robot = sim.model, sim.data, sim.robot
    angles, widths = (np.asarray(x) for x in robot.width_table)
    order = np.argsort(widths)

    def pose(width: float):
        q = float(np.interp(width, widths[order], angles[order]))
        mujoco.mj_resetData(m, d)
        d.qpos[sim.arm_qpos] = robot.home_qpos
        d.qpos[sim.finger_qpos[0]] = q
        _pose_coupled(sim, q)
        mujoco.mj_kinematics(m, d)
        return d.site_xmat[sim.tcp_site].reshape(3, 3).copy(), d.site_xpos[sim.tcp_site].copy()

    def visual_geoms(bodies):
        ids = {m.body(b).id for b in bodies}
        return [g for g in range(m.ngeom) if m.geom_bodyid[g] in ids and m.geom_group[g] <= 2
                and int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_MESH), int(mujoco.mjtGeom.mjGEOM_BOX))]

    def in_tcp(geoms, Rt, pt):
        parts = []
        for g in geoms:
            if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH):
                V, F = _mesh_arrays(m, g)
            else:
                V, F = _box_mesh(m.geom_size[g])
            Rg, pg = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
            parts.append((((V @ Rg.T + pg) - pt) @ Rt, F))
        offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
        return np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offsets)])

    adapter = m.site_bodyid[sim.tcp_site]
    gripper_bodies = [m.body(b).name for b in range(m.nbody) if _descends(m, b, adapter)]
    fingers = list(robot.finger_bodies)
    out: dict[str, np.ndarray] = {}
    Rt, pt = pose(LINKAGE_HAND_WIDTH)
    out["hand_vertices"], out["hand_faces"] = in_tcp(visual_geoms([b for b in gripper_bodies if b not in fingers]), Rt, pt)
    closed = float(widths.min())
    Rt, pt = pose(closed)
    for side, body in zip(("left", "right"), fingers):
        out[f"{side}_vertices"], out[f"{side}_faces"] = in_tcp(visual_geoms([body]), Rt, pt)
    ref = [(d.xpos[m.body(b).id] - pt) @ Rt for b in fingers]
    grid = np.arange(0.0, float(widths.max()) + OFFSET_STEP / 2, OFFSET_STEP)
    table = np.zeros((len(grid), 2, 3))
    for k, w in enumerate(grid):
        Rt, pt = pose(max(w, closed))
        for s, b in enumerate(fingers):
            table[k, s] = (d.xpos[m.body(b).id] - pt) @ Rt - ref[s]
    out["finger_offsets"] = table
    out["opening_step"] = np.array(OFFSET_STEP)
    for s, side in enumerate(("left", "right")):
        lateral = table[-1, s] * np.array([0.0, 1.0, 0.0])
        out[f"{side}_axis"] = lateral / np.linalg.norm(lateral)
    return out


def _pose_coupled(sim: AssemblySim, q: float) -> None:
    """Set every coupled joint of the linkage from the driver angle ``q`` (its equality's
    ``polycoef`` slope: the couplings are linear)."""
    m, d = sim.model, sim.data
    driver = m.joint(sim.robot.finger_joints[0]).id
    for e in range(m.neq):
        if m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and m.eq_obj2id[e] == driver:
            d.qpos[m.jnt_qposadr[m.eq_obj1id[e]]] = m.eq_data[e, 0] + m.eq_data[e, 1] * q


def _descends(m, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = m.body_parentid[body]
    return False


def write_hand_file(robot: str = "panda", path: str | Path | None = None) -> Path:
    """Write :func:`hand_meshes` as the ``.npz`` perception reads (default: where it looks)."""
    path = hand_file(robot) if path is None else Path(path)
    buf = io.BytesIO()
    np.savez_compressed(buf, **hand_meshes(robot))
    return write_bytes_atomic(path, buf.getvalue())


def ensure_hand_file(robot: str = "panda") -> Path:
    """The hand file perception reads, exported first if it is missing (about a second)."""
    path = hand_file(robot)
    return path if path.is_file() else write_hand_file(robot, path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--out", default=None, help="output .npz (default: $QDP_CACHE/hand/<robot>_hand.npz)")
    a = ap.parse_args(argv)
    print(write_hand_file(a.robot, a.out))


if __name__ == "__main__":
    main()
