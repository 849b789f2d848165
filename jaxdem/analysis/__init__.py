"""Measurements: jitted reductions on a final state (SPEC 3).

- :mod:`.packing`: volume fraction of the pile's bulk.
- :mod:`.orientation`: the order parameter S and f(theta).
- :mod:`.stress`: grain and mean stresses, principal directions, contact counts,
  pressure profiles and the load on the walls.
- :mod:`.janssen`: the Janssen fit of the wall load against depth.
- :mod:`.measure`: all of them for one state or a batch, as the result file stores them.
"""
