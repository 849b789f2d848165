"""The engine: one time step, pure and jitted.

- :mod:`.geometry`: closest points between segments, overlaps of rods and walls.
- :mod:`.contact`: the force law of one contact (Hertz, damping, friction).
- :mod:`.cohesion`: the short-range cohesive force and its switch impulses.
- :mod:`.pairs`, :mod:`.neighbors`: fixed-capacity neighbour lists and the flat pair list.
- :mod:`.forces`: the contact law lifted to the whole system.
- :mod:`.integrators`: velocity Verlet and Gear's predictor-corrector.
- :mod:`.deposition`: the feed (insertion under gravity) and the relaxation bookkeeping
  the stepped world carries.
- :mod:`.step`: ``step`` and ``batched_step``, the loop body under ``lax.scan``.
- :mod:`.state`, :mod:`.pytree`: the state pytrees; :mod:`.errors`: what a blow-up reports;
  :mod:`.host_arrays`: set-up arrays made on the host.

Nothing here reads files, prints or imports the host-side packages.
"""
