"""jaxdem: a JAX discrete-element simulator for packings of cohesive elongated grains."""

__version__ = "0.1.0"

from . import xla_options

xla_options.apply()  # before anything starts a backend

from .run import checkpoint
from .engine.errors import CapacityError, SimulationError
from .io.results import read_result, read_scene, write_result, write_run
from .analysis.janssen import JanssenFit, fit_janssen
from .analysis.measure import make_measure, measure
from .analysis.orientation import order_parameter, orientation_histogram
from .analysis.packing import Packing, packing
from .analysis.stress import (contact_counts, grain_stress, load_balance, mean_stress,
                              pressure_profile, principal_direction)
from .protocol.model import (Simulation, Wall, prepare_configuration, prepare_deposition,
                             prepare_depositions, time_step)
from .protocol.presets import preset_scene, projection
from .protocol.similarity import largest_softening, soften
from .run.runner import Runner
from .protocol.scene import ConfigError, Scene

__all__ = [
    "CapacityError", "ConfigError", "JanssenFit", "Packing", "Runner", "Scene", "Simulation",
    "SimulationError", "Wall", "checkpoint", "contact_counts", "fit_janssen", "grain_stress",
    "load_balance", "make_measure", "mean_stress", "measure", "order_parameter",
    "orientation_histogram", "packing", "prepare_configuration", "prepare_deposition",
    "prepare_depositions", "pressure_profile", "principal_direction", "read_result", "read_scene",
    "time_step", "write_result", "write_run", "largest_softening", "preset_scene", "projection",
    "soften",
]
