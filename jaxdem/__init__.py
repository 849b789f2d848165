"""jaxdem: a JAX discrete-element simulator for packings of cohesive elongated grains."""

__version__ = "0.1.0"

from .errors import CapacityError, SimulationError
from .model import Simulation, Wall, prepare_configuration, prepare_deposition, time_step
from .runner import Runner
from .scene import ConfigError, Scene

__all__ = [
    "CapacityError", "ConfigError", "Runner", "Scene", "Simulation", "SimulationError", "Wall",
    "prepare_configuration", "prepare_deposition", "time_step",
]
