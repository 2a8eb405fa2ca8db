"""Built-in constraint sets: box limits (closed form) and convex sets (cvxpy + batched fast path).

Importing this package registers every built-in constraint builder:

* ``box`` (:mod:`dmpc.constraints.box`): elementwise limits and rate limits, closed form;
* ``polytope``, ``norm_ball``, ``affine_eq``, ``rate_limit`` (:mod:`dmpc.constraints.convex`):
  exact Euclidean projections, ``method: fast`` (batched torch) or ``method: cvxpy`` (reference).

:class:`Intersection` (:mod:`dmpc.constraints.intersection`) projects onto several sets jointly.
"""

from dmpc.constraints.base import ConstraintSet
from dmpc.constraints.box import Box, box
from dmpc.constraints.convex import AffineEq, NormBall, Polytope, RateLimit, affine_eq, norm_ball, polytope, rate_limit
from dmpc.constraints.expressible import ExpressibleSet
from dmpc.constraints.intersection import Intersection

__all__ = [
    "AffineEq",
    "Box",
    "ConstraintSet",
    "ExpressibleSet",
    "Intersection",
    "NormBall",
    "Polytope",
    "RateLimit",
    "affine_eq",
    "box",
    "norm_ball",
    "polytope",
    "rate_limit",
]
