"""Files: what a run writes and reads.

- :mod:`.results`: the HDF5 result file (SPEC 4) and atomic writes.
- :mod:`.outputs`: output paths checked before any compilation.
- :mod:`.frames`: trajectory frames recorded during a run.
- :mod:`.export`: frames and results exported for other tools.

The result file's functions are re-exported here: ``jaxdem.io.read_result`` is
:func:`jaxdem.io.results.read_result`.
"""

from .results import (ResultFileError, atomic_path, check_result_file, open_result,
                      read_result, read_scene, write_result, write_run)

__all__ = ["ResultFileError", "atomic_path", "check_result_file", "open_result", "read_result",
           "read_scene", "write_result", "write_run"]
