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
    if robot != "panda":
        raise ValueError(f"hand geometry is exported for the 'panda' only, got {robot!r}")
    sim = AssemblySim(SimConfig(furniture="one_leg", robot=robot))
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
