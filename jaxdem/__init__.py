"""jaxdem: a JAX discrete-element simulator for packings of cohesive elongated grains."""

__version__ = "0.1.0"

from . import checkpoint
from .errors import CapacityError, SimulationError
from .io import read_result, read_scene, write_result, write_run
from .model import (Simulation, Wall, prepare_configuration, prepare_deposition,
                    prepare_depositions, time_step)
from .runner import Runner
from .scene import ConfigError, Scene

__all__ = [
    "CapacityError", "ConfigError", "Runner", "Scene", "Simulation", "SimulationError", "Wall",
    "checkpoint", "prepare_configuration", "prepare_deposition", "prepare_depositions",
    "read_result", "read_scene", "time_step", "write_result", "write_run",
]
