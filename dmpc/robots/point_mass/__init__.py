"""Toy systems for tests, examples and benchmarks."""

from dmpc.robots.point_mass.dynamics import DT, PointMass, generate_dataset, make_windows, point_mass_layout

__all__ = ["DT", "PointMass", "generate_dataset", "make_windows", "point_mass_layout"]
