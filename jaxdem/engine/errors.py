"""Errors carried as values inside compiled code and raised once on the host."""

from __future__ import annotations

OK = 0
NON_FINITE = 1
DEEP_OVERLAP = 2
CROSSING = 3
FEED_STALLED = 4

MAX_OVERLAP = 0.1  # [w]: a blow-up once any overlap exceeds this (or twice the expected one)

_WHAT = {
    NON_FINITE: "position or velocity became non-finite (NaN or inf)",
    DEEP_OVERLAP: "overlap {value:.4g} w exceeds the limit (0.1 w, or twice the deepest overlap the scene expects)",
    CROSSING: "core segments of two grains cross (interpenetration)",
    FEED_STALLED: ("no room to insert this grain for {value:.3g} s: the pile has reached the "
                   "insertion band (raise box_height, or use insertion = \"surface\")"),
}


class SimulationError(RuntimeError):
    """A numerical blow-up: names the step, the grain and the cause."""

    def __init__(self, code: int, step: int, grain: int, value: float, hint: str = "",
                 batch_index: int | None = None):
        self.code, self.step, self.grain, self.value = int(code), int(step), int(grain), float(value)
        where = f"scene {batch_index}, " if batch_index is not None else ""
        what = _WHAT.get(self.code, f"error code {self.code}").format(value=self.value)
        msg = f"{where}step {self.step}, grain {self.grain}: {what}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)


class CapacityError(RuntimeError):
    """A neighbour list or cell grid could not be grown to fit."""
