"""The virtual operator models by name (`SimConfig.operator`, `ammt sim --operator`): one
registry over the modules that define them, so none of them imports another to register."""

from __future__ import annotations

from sim_backends.explorer import ExplorerModel
from sim_backends.operator import OperatorModel, V1Model, V2Model

OPERATORS: dict[str, OperatorModel] = {
    "v1": V1Model(),
    "v2": V2Model(),
    "explorer": ExplorerModel(),
}
"""v1 and v2 (`sim_backends.operator`), the JND staircase's explorer
(`sim_backends.explorer`)."""
