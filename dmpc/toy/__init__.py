"""Toy systems for tests, examples and benchmarks."""

from dmpc.toy.point_mass import DT, PointMass, generate_dataset, make_windows, point_mass_layout

__all__ = ["DT", "PointMass", "generate_dataset", "make_windows", "point_mass_layout"]
