"""A serial Chain from a URDF file or string, and a Chain back to URDF (for Pinocchio / adam as oracles).

Only what a fixed-base serial arm needs: the path of joints from the root link
to ``tip`` (default: the deepest link); revolute and continuous joints become
chain joints, fixed joints are folded in (their transforms into the next
joint's fixed transform, their links' inertia into the moving link before
them, by the parallel-axis theorem). Prismatic and floating joints on the path
are refused. Parsed with the standard library (xml.etree).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .chain import Chain, make_chain


def rpy_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw to a rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll).

    Args:
        rpy (array_like): ``(roll, pitch, yaw)`` in rad.

    Returns:
        The ``(3, 3)`` rotation.
    """
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_rpy(R: np.ndarray) -> np.ndarray:
    """The inverse of ``rpy_matrix`` (pitch in [-pi/2, pi/2]).

    Args:
        R (np.ndarray): A ``(3, 3)`` rotation.

    Returns:
        ``(roll, pitch, yaw)``.
    """
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) > 1e-9:
        return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])
    return np.array([np.arctan2(-R[1, 2], R[1, 1]), pitch, 0.0])


def _vec(el, attr: str, default: str) -> np.ndarray:
    return np.array([float(v) for v in (el.get(attr, default) if el is not None else default).split()])


def _origin(el) -> tuple[np.ndarray, np.ndarray]:
    o = el.find("origin") if el is not None else None
    return rpy_matrix(_vec(o, "rpy", "0 0 0")), _vec(o, "xyz", "0 0 0")


def _inertial(link) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, com, inertia about the com) of a link in its own frame."""
    el = link.find("inertial")
    if el is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    R, c = _origin(el)
    m = float(el.find("mass").get("value")) if el.find("mass") is not None else 0.0
    i = el.find("inertia")
    g = (lambda k: float(i.get(k, "0"))) if i is not None else (lambda k: 0.0)
    I = np.array([[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")], [g("ixz"), g("iyz"), g("izz")]])
    return m, c, R @ I @ R.T


def _merge(a, b):
    """Two rigid bodies (mass, com, inertia about com) in one frame, as one."""
    (ma, ca, Ia), (mb, cb, Ib) = a, b
    m = ma + mb
    if m <= 0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    c = (ma * ca + mb * cb) / m

    def shift(mass, r):  # parallel axis: inertia of a point mass at r about the origin
        return mass * (np.dot(r, r) * np.eye(3) - np.outer(r, r))

    return m, c, Ia + shift(ma, ca - c) + Ib + shift(mb, cb - c)


def load_urdf(source: str | Path, tip: str | None = None, gravity=(0.0, 0.0, -9.81)) -> Chain:
    """The serial Chain of a URDF from its root link to ``tip``.

    Args:
        source (str | Path): A path to a ``.urdf`` file, or the URDF text itself.
        tip (str | None): Name of the last link; default None: the deepest link of the tree.
        gravity (array_like): Gravity in the root frame; default (0, 0, -9.81).

    Returns:
        The Chain (joint names from the URDF).

    Raises:
        ValueError: Not a URDF robot, an unknown ``tip``, no moving joint, or a prismatic/floating joint on the path.
    """
    text = str(source)
    if not text.lstrip().startswith("<"):
        text = Path(source).read_text()
    root = ET.fromstring(text)
    if root.tag != "robot":
        raise ValueError("not a URDF: the root element must be <robot>")
    links = {el.get("name"): el for el in root.findall("link")}
    joints = root.findall("joint")
    by_child = {j.find("child").get("link"): j for j in joints}
    children = {j.find("parent").get("link") for j in joints}
    base = [name for name in links if name not in by_child]
    if len(base) != 1:
        raise ValueError(f"a URDF tree has one root link, found {base}")

    def depth(name):
        d = 0
        while name in by_child:
            name, d = by_child[name].find("parent").get("link"), d + 1
        return d

    if tip is None:
        leaves = [name for name in links if name not in children]
        tip = max(leaves, key=depth)
    if tip not in links:
        raise ValueError(f"unknown tip link {tip!r}")
    path, name = [], tip
    while name in by_child:
        path.append(by_child[name])
        name = by_child[name].find("parent").get("link")
    path.reverse()
    R_acc, p_acc = np.eye(3), np.zeros(3)  # fixed transform since the last moving link
    R0, p0, axes, bodies, names = [], [], [], [], []
    for j in path:
        kind = j.get("type")
        R, p = _origin(j)
        child = links[j.find("child").get("link")]
        if kind == "fixed":
            if bodies:  # fold the child's inertia into the last moving link (its frame: R_acc R, p_acc + R_acc p)
                m, c, I = _inertial(child)
                Rc, pc = R_acc @ R, p_acc + R_acc @ p
                bodies[-1] = _merge(bodies[-1], (m, pc + Rc @ c, Rc @ I @ Rc.T))
            p_acc, R_acc = p_acc + R_acc @ p, R_acc @ R
            continue
        if kind not in ("revolute", "continuous"):
            raise ValueError(f"joint {j.get('name')!r} is {kind}: only revolute, continuous and fixed joints")
        R0.append(R_acc @ R)
        p0.append(p_acc + R_acc @ p)
        axes.append(_vec(j.find("axis"), "xyz", "1 0 0"))
        bodies.append(_inertial(child))
        names.append(j.get("name"))
        R_acc, p_acc = np.eye(3), np.zeros(3)
    if not names:
        raise ValueError("the URDF path to the tip has no moving joint")
    mass, com, inertia = (np.array([b[k] for b in bodies]) for k in range(3))
    return make_chain(np.array(R0), np.array(p0), np.array(axes), mass, com, inertia, gravity, names)


def to_urdf(chain: Chain, name: str = "chain") -> str:
    """The chain as URDF text (links ``base``, ``link1..n``; joints named as the chain's), e.g. for Pinocchio.

    Args:
        chain: The chain.
        name: The robot's name.

    Returns:
        URDF XML text.
    """
    f = lambda v: " ".join(f"{x:.17g}" for x in v)  # noqa: E731
    out = [f'<robot name="{name}">', '  <link name="base"/>']
    for i in range(chain.dof):
        I = chain.inertia[i]
        out += [f'  <link name="link{i + 1}"><inertial><origin xyz="{f(chain.com[i])}" rpy="0 0 0"/>'
                f'<mass value="{chain.mass[i]:.17g}"/><inertia ixx="{I[0, 0]:.17g}" ixy="{I[0, 1]:.17g}" '
                f'ixz="{I[0, 2]:.17g}" iyy="{I[1, 1]:.17g}" iyz="{I[1, 2]:.17g}" izz="{I[2, 2]:.17g}"/>'
                '</inertial></link>',
                f'  <joint name="{chain.names[i]}" type="revolute"><parent link="{"base" if i == 0 else f"link{i}"}"/>'
                f'<child link="link{i + 1}"/><origin xyz="{f(chain.p0[i])}" rpy="{f(matrix_rpy(chain.R0[i]))}"/>'
                f'<axis xyz="{f(chain.axis[i])}"/><limit lower="-6.3" upper="6.3" effort="1e6" velocity="100"/>'
                '</joint>']
    out.append("</robot>")
    return "\n".join(out)
