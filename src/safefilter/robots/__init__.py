"""Rigid-body dynamics of serial arms in JAX (Sec. VII-B): chain.py (RNEA, M, b, forward dynamics, kinematics),
urdf.py (a Chain from a URDF, and back), data.py (where example-robot-data keeps its URDFs)."""

from .chain import (Chain, bias, forward_dynamics, link_frames, make_chain, mass_matrix,  # noqa: F401
                    mass_matrix_inverse, point_jacobians, points, rnea)
from .data import example_robot_urdf  # noqa: F401
from .urdf import load_urdf, matrix_rpy, rpy_matrix, to_urdf  # noqa: F401

__all__ = ["Chain", "make_chain", "rnea", "mass_matrix", "mass_matrix_inverse", "bias", "forward_dynamics",
           "link_frames", "points", "point_jacobians", "load_urdf", "to_urdf", "rpy_matrix", "matrix_rpy",
           "example_robot_urdf"]
