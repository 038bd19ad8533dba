"""The arms of Sec. VII-B: ABB IRB 6640-185/2.80 (kinematics from ABB's product specification, assumed
inertias, docs/manipulator.md) and the UR10 from its URDF (example-robot-data), each with collision
spheres along every link (55)-(56), torque and speed limits, and the backup configuration of (53)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...robots import Chain, example_robot_urdf, load_urdf, make_chain

DEG = np.pi / 180.0


@dataclass(frozen=True)
class Arm:
    """A fixed-base 6-joint arm and what the scenario needs of it.

    Attributes:
        name: Short name ('irb6640', 'ur10').
        chain: The rigid-body model (safefilter.robots.Chain).
        sphere_link: ``(K,)`` link index of each collision sphere.
        sphere_offset: ``(K, 3)`` sphere centres in their links' frames, m.
        sphere_radius: ``(K,)`` radii, m.
        tau_max: ``(6,)`` torque limits |tau_i| <= tau_max_i, N m.
        qd_max: ``(6,)`` joint speed limits, rad/s (sampling domain, nominal controller).
        q_lo, q_hi: ``(6,)`` joint ranges, rad (sampling domain, targets).
        backup_q: ``(2,)`` centre of the backup box (53) for joints 2 and 3, rad.
        backup_half: ``(2,)`` half-widths of that box, rad (pi/12 in the paper).
        home: ``(6,)`` the start configuration.
        tool: ``(link, (3,) offset)`` of the end-effector point.
        targets: ``(J, 3)`` the task cycle's end-effector targets, m (base frame).
    """

    name: str
    chain: Chain
    sphere_link: np.ndarray
    sphere_offset: np.ndarray
    sphere_radius: np.ndarray
    tau_max: np.ndarray
    qd_max: np.ndarray
    q_lo: np.ndarray
    q_hi: np.ndarray
    backup_q: np.ndarray
    backup_half: np.ndarray
    home: np.ndarray
    tool: tuple
    targets: np.ndarray


def _rod(m: float, length: float, radius: float, axis: int) -> np.ndarray:
    """Inertia of a uniform solid cylinder about its centre, its axis along coordinate ``axis``."""
    perp = m * (3 * radius ** 2 + length ** 2) / 12.0
    I = np.full(3, perp)
    I[axis] = m * radius ** 2 / 2.0
    return np.diag(I)


def _tool_targets(chain: Chain, tool: tuple, configs, wrist=(0.0, 0.0, 0.0)) -> np.ndarray:
    """End-effector targets (J, 3): the tool point at joint configurations (q1, q2, q3) with the wrist given."""
    from ...robots import points

    return np.array([np.asarray(points(chain, np.array(list(c) + list(wrist)), np.array([tool[0]]), tool[1][None]))[0]
                     for c in configs])


def irb6640(payload: float = 50.0) -> Arm:
    """ABB IRB 6640-185/2.80: offsets 0.78, 0.32, 1.075, 0.2, 1.392, 0.2 m (ABB product specification).

    Frames: all joint frames parallel to the base at q = 0 (ABB's zero: lower arm vertical, upper arm
    horizontal); axes z, y, y, x, y, x; q3 = -pi/2 points the upper arm (forearm) straight up, so the
    backup box (53) q2 in [-pi/12, pi/12], q3 in [-7pi/12, -5pi/12] folds the arm into a vertical tube.
    Masses and inertias are assumptions (ABB publishes none): uniform cylinders, total moving mass
    ~830 kg + ``payload`` (robot weight 1310-1405 kg in ABB's data sheet). Torque limits assumed.

    Args:
        payload: Mass at the flange, kg (rated 185 kg; default 50 kg).

    Returns:
        The Arm.
    """
    R0 = np.tile(np.eye(3), (6, 1, 1))
    p0 = np.array([[0, 0, 0], [0.32, 0, 0.78], [0, 0, 1.075], [0, 0, 0.2], [1.392, 0, 0], [0, 0, 0]], float)
    axis = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], float)
    m_tool = 5.0 + payload
    mass = np.array([420.0, 180.0, 150.0, 80.0, 25.0, m_tool])
    com = np.array([[0.15, 0, 0.55], [0, 0, 0.5375], [0.1, 0, 0.15], [0.6, 0, 0], [0, 0, 0], [0.25, 0, 0]])
    inertia = np.array([_rod(420.0, 1.0, 0.45, 2), _rod(180.0, 1.075, 0.15, 2), _rod(150.0, 0.5, 0.3, 0),
                        _rod(80.0, 1.2, 0.12, 0), _rod(25.0, 0.3, 0.12, 0), _rod(m_tool, 0.2, 0.15, 0)])
    chain = make_chain(R0, p0, axis, mass, com, inertia, names=[f"axis{i}" for i in range(1, 7)])
    link = np.array([0, 1, 1, 1, 2, 3, 3, 3, 4, 5])
    offset = np.array([[0.2, 0, 0.6], [0, 0, 0.25], [0, 0, 0.55], [0, 0, 0.85], [0.0, 0, 0.1],
                       [0.35, 0, 0], [0.7, 0, 0], [1.05, 0, 0], [0, 0, 0], [0.25, 0, 0]])
    radius = np.array([0.45, 0.22, 0.22, 0.22, 0.3, 0.2, 0.2, 0.2, 0.18, 0.2])
    # a work cycle within reach of the backup manoeuvre over T = 1.5 s (joints 2, 3 within ~0.6 rad of S_b)
    targets = _tool_targets(chain, (5, np.array([0.2, 0.0, 0.0])),
                            [(0.7, 0.35, -1.0), (0.0, 0.5, -0.95), (-0.7, 0.35, -1.0), (0.0, 0.15, -1.3)])
    return Arm("irb6640", chain, link, offset, radius,
               tau_max=np.array([7000.0, 12000.0, 6000.0, 1200.0, 1200.0, 600.0]),
               qd_max=np.array([100.0, 90.0, 90.0, 170.0, 120.0, 190.0]) * DEG,
               q_lo=np.array([-170.0, -65.0, -180.0, -300.0, -120.0, -360.0]) * DEG,
               q_hi=np.array([170.0, 85.0, 70.0, 300.0, 120.0, 360.0]) * DEG,
               backup_q=np.array([0.0, -np.pi / 2]), backup_half=np.array([np.pi / 12, np.pi / 12]),
               home=np.array([0.0, 0.0, -np.pi / 2, 0.0, 0.0, 0.0]),
               tool=(5, np.array([0.2, 0.0, 0.0])), targets=targets)


def ur10() -> Arm:
    """Universal Robots UR10 from example-robot-data's URDF (inertias and effort limits from the URDF).

    Its zero pose has the arm horizontal; shoulder_lift = -pi/2 with elbow = 0 stands it straight up, the
    analogue of the IRB's folded tube, so the backup box is joints 2, 3 within pi/12 of (-pi/2, 0).

    Returns:
        The Arm.

    Raises:
        ImportError: example-robot-data is not installed (``pip install 'safefilter[robots]'``).
    """
    chain = load_urdf(example_robot_urdf("ur_description/urdf/ur10_robot.urdf"), tip="wrist_3_link")
    link = np.array([0, 1, 1, 1, 2, 2, 2, 3, 4, 5])
    offset = np.array([[0, 0, 0], [0, 0, 0.0], [0, 0, 0.3], [0, 0, 0.612], [0, 0, 0.0], [0, 0, 0.29],
                       [0, 0, 0.5723], [0, 0, 0], [0, 0, 0], [0, 0.15, 0]])
    radius = np.array([0.1, 0.1, 0.08, 0.08, 0.07, 0.06, 0.06, 0.06, 0.06, 0.08])
    targets = _tool_targets(chain, (5, np.array([0.0, 0.1, 0.0])),
                            [(0.7, -1.0, 0.6), (0.0, -0.9, 0.7), (-0.7, -1.0, 0.6), (0.0, -1.3, 0.3)],
                            wrist=(-np.pi / 2, 0.0, 0.0))
    return Arm("ur10", chain, link, offset, radius,
               tau_max=np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0]),
               qd_max=np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2]),
               q_lo=np.full(6, -2 * np.pi), q_hi=np.full(6, 2 * np.pi),
               backup_q=np.array([-np.pi / 2, 0.0]), backup_half=np.array([np.pi / 12, np.pi / 12]),
               home=np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0]),
               tool=(5, np.array([0.0, 0.1, 0.0])), targets=targets)


ARMS = {"irb6640": irb6640, "ur10": ur10}
