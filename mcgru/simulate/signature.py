"""What a simulator takes and gives, by name and unit: the one description everything downstream
derives from (the dataset's arrays and attributes, the scalers, the network's sizes, the tables,
figures and metric names, the flags of `mcgru predict` and `mcgru simulate`).

* `Input`: a per-structure argument of the simulator (its keyword, unit, valid bounds and the
  column of the structure tables it is read from), e.g. the column's height (m).
* `Feature`: a number the network is fed about a structure, derived from the inputs by the
  simulator (paper eq. 4: mass kg and stiffness N/m), with the scaling that maps it to [-1, 1].
* `Response`: one output history, e.g. the displacement of a floor (m); the network's head
  predicts every response.
* `Drift`: which response (less the one ``below`` it, for an inter-storey drift), divided by
  which length input, is a drift. A simulator declares none, one (the column's top
  displacement over its height) or several (a frame's storeys); the largest |drift| of a step
  is what truncates a history (the case's ``truncation_drift``) and what exceedance is scored on.

`Signature` gathers them with the simulator's name and the model options the features depend
on; `Signature.to_dict` is plain containers (a dataset attribute, a checkpoint's
hyper-parameters) and `Signature.from_dict` reads them back.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

SCALINGS = ("linear", "log")
"""How a feature is mapped to [-1, 1]: min-max of the value, or of its logarithm."""


def _check_name(kind: str, name) -> None:
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"{kind} name {name!r} must be a Python identifier (it is a keyword argument "
                         "and a command-line flag)")


@dataclasses.dataclass(frozen=True)
class Input:
    """A per-structure input: keyword ``name``, ``unit``, valid values ``low < value < high``
    (``bounds``), read from the structure tables' column ``column`` (default: ``name``)."""

    name: str
    unit: str
    bounds: tuple[float, float] = (0.0, math.inf)
    column: str | None = None

    def __post_init__(self):
        _check_name("input", self.name)
        low, high = self.bounds
        if not low < high:
            raise ValueError(f"input {self.name}: bounds must be (low, high) with low < high, got {self.bounds!r}")

    @property
    def table_column(self) -> str:
        return self.column or self.name

    def check(self, value: float) -> float:
        """``value`` as a float; ValueError naming the input unless finite and within the bounds."""
        from mcgru.units import with_unit

        value = float(value)
        low, high = self.bounds
        if not (math.isfinite(value) and low < value < high):
            raise ValueError(f"{with_unit(f'{self.name} = {value!r}', self.unit)}: must lie in ({low:g}, {high:g})")
        return value


@dataclasses.dataclass(frozen=True)
class Feature:
    """A structure feature the network is fed: ``name``, ``unit``, ``scaling`` in `SCALINGS`."""

    name: str
    unit: str
    scaling: str = "linear"

    def __post_init__(self):
        _check_name("feature", self.name)
        if self.scaling not in SCALINGS:
            raise ValueError(f"feature {self.name}: scaling {self.scaling!r} is not valid; "
                             f"valid: {', '.join(SCALINGS)}")


@dataclasses.dataclass(frozen=True)
class Response:
    """An output history: ``name``, ``unit``."""

    name: str
    unit: str

    def __post_init__(self):
        _check_name("response", self.name)


@dataclasses.dataclass(frozen=True)
class Drift:
    """A drift ratio: (response ``response`` - response ``below``) / input ``length``; without
    ``below`` the response itself (relative to the ground) over the length."""

    response: str
    length: str
    below: str | None = None

    @property
    def label(self) -> str:
        """``"floor_2 - floor_1 / storey_height"``, ``"displacement / height"``."""
        return f"{self.response}{f' - {self.below}' if self.below else ''} / {self.length}"


@dataclasses.dataclass(frozen=True)
class Signature:
    """A simulator's inputs, features, responses and drifts, and the model options its features
    were derived with (plain containers)."""

    simulator: str
    inputs: tuple[Input, ...]
    features: tuple[Feature, ...]
    responses: tuple[Response, ...]
    drifts: tuple[Drift, ...] = ()
    model_options: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for kind, items in (("inputs", self.inputs), ("features", self.features), ("responses", self.responses)):
            names = [item.name for item in items]
            if not names:
                raise ValueError(f"simulator {self.simulator}: declares no {kind}")
            if len(set(names)) != len(names):
                raise ValueError(f"simulator {self.simulator}: {kind} {names} name one twice")
        units = {i.name: i.unit for i in self.inputs}
        for feature in self.features:
            if feature.name in units and units[feature.name] != feature.unit:
                raise ValueError(f"simulator {self.simulator}: input and feature {feature.name} differ in unit "
                                 f"({units[feature.name]} vs {feature.unit}): one name is one quantity")
        for drift in self.drifts:
            for kind, name in (("response", drift.response), ("below", drift.below)):
                if name is not None and name not in self.response_names:
                    raise ValueError(f"simulator {self.simulator}: drift {kind} {name!r} is not "
                                     f"one of its responses {', '.join(self.response_names)}")
            if drift.length not in self.input_names:
                raise ValueError(f"simulator {self.simulator}: drift length {drift.length!r} is not "
                                 f"one of its inputs {', '.join(self.input_names)}")

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.inputs)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.features)

    @property
    def response_names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.responses)

    def drift_histories(self, responses, lengths: Mapping) -> np.ndarray:
        """The declared drifts' histories [.., T, D] (signed ratios) of ``responses`` [.., T, R],
        with ``lengths`` {length input: value or [..]} (one per leading index); [.., T, 0]
        without drifts."""
        responses = np.asarray(responses, dtype=np.float64)
        histories = []
        for drift in self.drifts:
            relative = responses[..., self.response_names.index(drift.response)]
            if drift.below is not None:
                relative = relative - responses[..., self.response_names.index(drift.below)]
            histories.append(relative / np.asarray(lengths[drift.length], dtype=np.float64)[..., None])
        return np.stack(histories, axis=-1) if histories else np.zeros((*responses.shape[:-1], 0))

    @property
    def headline(self) -> int:
        """The response the figures show: that of the first drift (the column's top, a frame's
        first storey), else the first."""
        return self.response_names.index(self.drifts[0].response) if self.drifts else 0

    def check_inputs(self, values: Mapping[str, float]) -> dict[str, float]:
        """{input: float} of exactly the inputs, each within its bounds; ValueError naming the
        missing or unknown names and the valid ones otherwise."""
        missing = [name for name in self.input_names if name not in values]
        unknown = [name for name in values if name not in self.input_names]
        if missing or unknown:
            problem = "; ".join(filter(None, [missing and f"missing {', '.join(missing)}",
                                              unknown and f"unknown {', '.join(unknown)}"]))
            raise ValueError(f"simulator {self.simulator} takes the inputs {', '.join(self.input_names)}: {problem}")
        return {item.name: item.check(values[item.name]) for item in self.inputs}

    def label(self, values: Mapping[str, float]) -> str:
        """``"height 1.6 m, axial_ratio 0.38"``, ``"mass 220 kg, stiffness 90 kN/m"``: a structure
        in its own terms (its inputs, `mcgru.units.format_value`)."""
        from mcgru.units import format_value

        return ", ".join(f"{item.name} {format_value(values[item.name], item.unit)}" for item in self.inputs)

    def to_dict(self) -> dict:
        """Plain containers (JSON, ``torch.load(weights_only=True)``)."""
        return {"simulator": self.simulator,
                "inputs": [{"name": i.name, "unit": i.unit, "bounds": [float(b) for b in i.bounds]}
                           for i in self.inputs],
                "features": [dataclasses.asdict(f) for f in self.features],
                "responses": [dataclasses.asdict(r) for r in self.responses],
                "drifts": [dataclasses.asdict(d) for d in self.drifts],
                "model_options": dict(self.model_options)}

    @classmethod
    def from_dict(cls, content: Mapping) -> Signature:
        return cls(simulator=content["simulator"],
                   inputs=tuple(Input(i["name"], i["unit"], tuple(i["bounds"])) for i in content["inputs"]),
                   features=tuple(Feature(**f) for f in content["features"]),
                   responses=tuple(Response(**r) for r in content["responses"]),
                   drifts=tuple(Drift(**d) for d in content["drifts"]),
                   model_options=dict(content.get("model_options") or {}))

    def same_quantities(self, other: Signature) -> bool:
        """The same inputs, features, responses and drifts by name and unit (bounds, options and
        the simulator's name aside): what a trained network and a dataset must share."""
        def quantities(s):
            return ([(i.name, i.unit) for i in s.inputs], [(f.name, f.unit) for f in s.features],
                    [(r.name, r.unit) for r in s.responses], s.drifts)
        return quantities(self) == quantities(other)
