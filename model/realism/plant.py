"""The true plant of an episode: parameters and structural options, apart from any controller's model.

A controller is designed on a model (its own parameters and friction law); the plant it
runs on may differ (identification error, randomised plants, realism options). Keeping
the two as separate records is what lets "designed on the nominal model, run on another
plant" be stated anywhere an episode is described.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import lru_cache

from ..params import GraspParams
from ..symbolic.dynamics import GraspModel, ModelOptions


@dataclass(frozen=True)
class Plant:
    """What the simulator integrates: the parameters and the structural options of the true system."""

    params: GraspParams = field(default_factory=GraspParams)
    """Physical parameters of the true system (SI units, :class:`GraspParams`)."""
    options: ModelOptions = field(default_factory=ModelOptions)
    """Structural options of the true system (friction law, added states)."""

    def __post_init__(self) -> None:
        if not isinstance(self.params, GraspParams):
            raise TypeError(f"Plant.params must be a GraspParams, got {type(self.params).__name__}")
        if not isinstance(self.options, ModelOptions):
            raise TypeError(f"Plant.options must be a ModelOptions, got {type(self.options).__name__}")

    def model(self) -> GraspModel:
        """The symbolic model of this plant (built once per plant and process)."""
        return _model(self.params, self.options)

    def describe(self) -> dict:
        """Parameters and options as plain data, for metrics files, datasets and cards."""
        return {"params": self.params.to_dict(), "options": asdict(self.options)}


@lru_cache(maxsize=32)
def _model(params: GraspParams, options: ModelOptions) -> GraspModel:
    return GraspModel(params, options)


__all__ = ["Plant"]
