"""Protocols: how a deposition is set up, and the rules that make one cheaper.

- :mod:`.similarity`: softening the contact while keeping its dimensionless
  groups (restitution, friction, stiffness ratio, Bond number, cohesion range),
  and the overlap bound that limits it.
- :mod:`.restitution`: the restitution coefficients of a scene's contact,
  measured by the engine on two-body impacts.
"""

from .similarity import SofteningLimit, largest_softening, soften

__all__ = ["SofteningLimit", "largest_softening", "soften"]
