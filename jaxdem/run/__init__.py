"""The host side: chunks, batches, devices, checkpoints.

- :mod:`.runner`: the :class:`~jaxdem.run.runner.Runner`, which scans the jitted step in
  chunks and checks its flags (overflow, blow-up, relaxed) between them.
- :mod:`.sweep_file`: the sweep file's format; :mod:`.sweep`: running a sweep;
  :mod:`.sweep_command`: ``jaxdem sweep`` on the command line;
  :mod:`.sweep_batch`, :mod:`.sweep_checks`: one batch of a sweep, and the checks before it.
- :mod:`.sharding`: batches of scenes laid out over devices with ``jax.sharding``.
- :mod:`.checkpoint`: saving and resuming a run.
"""
