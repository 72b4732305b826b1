"""Structural simulators behind one contract: ground acceleration [n, T] (m/s²) in, displacement
[n, T] (m) out, SI units throughout.

- `mcgru.simulate.linear`: linear SDOF, paper eq. (7), exact for piecewise-linear excitation.
- `mcgru.simulate.bouc_wen`: Bouc-Wen hysteretic SDOF, paper eq. (11)-(12), RK4 with sub-steps.
- `mcgru.simulate.column`: OpenSees RC column (Ang et al. 1981 No. 3), run in worker processes.

Each module keeps its own batch function (``simulate``) and publishes a `Simulator`, the contract
the dataset cache, the CLI and the benchmark use, as ``SIMULATOR``; `get` looks it up by the name
a case config gives (`REGISTRY`), importing only that module (so OpenSees loads only with the
column). Inputs are validated by `mcgru.simulate._inputs.check_batch`.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import importlib
import importlib.util
from collections.abc import Callable, Iterator, Mapping

import numpy as np

from mcgru.simulate._inputs import check_batch

STATUSES = ("ok", "collapsed", "failed", "timeout")
"""Outcome of one analysis: "ok" (integrated to its end), "collapsed" (the drift passed the
collapse limit: the history up to there is kept), "failed" (no convergence), "timeout"."""

REGISTRY = {
    "linear": "mcgru.simulate.linear",
    "bouc_wen": "mcgru.simulate.bouc_wen",
    "column": "mcgru.simulate.column",
}
"""Simulator name (a case config's ``simulator.name``) -> module publishing ``SIMULATOR``."""

Result = tuple[int, np.ndarray, str, str]
"""(row index, displacement [T] m, status in `STATUSES`, reason: why not ok, "" if nothing to say)."""


@dataclasses.dataclass(frozen=True)
class StructureInput:
    """One per-structure parameter of a simulator: its keyword, the column of the structure
    tables (`configs/structures/*.yaml`) it is read from, and its unit."""

    name: str
    table_column: str
    unit: str


@dataclasses.dataclass(frozen=True)
class Simulator:
    """The contract every simulator meets.

    Attributes:
        name: its key in `REGISTRY`.
        structure_inputs: the per-structure keyword arguments of ``simulate_iter`` and
            ``properties``, each an array [n].
        simulate_iter: ``(ground_acceleration [n, T], dt, **structure, **options)`` -> an
            iterator of `Result`, exactly one per row, in any order; inputs are checked
            (ValueError naming the argument) before any analysis runs.
        properties: ``(**structure, **model options)`` -> [n, 2] (mass kg, stiffness N/m), what
            the network is fed about each structure.
        model_options: the keyword options that change ``properties`` too (not only the
            analysis), passed to both.
        sources: modules whose code makes the numbers: their code (without comments and
            docstrings) enters every dataset hash through `code_digest`.
        examples: typical structures ({input: [n]}) and a PGA (g) for benchmarks.
        batched: one ``simulate_iter`` computes many rows at once (the SDOF oscillators); False
            when every analysis is a process of its own (the column).
        distributed: ``simulate_iter`` takes ``scheduler=`` (a Dask distributed scheduler's
            address or client) and runs its analyses on that cluster (the column); the
            vectorised simulators run in the calling process.
    """

    name: str
    structure_inputs: tuple[StructureInput, ...]
    simulate_iter: Callable[..., Iterator[Result]]
    properties: Callable[..., np.ndarray]
    model_options: tuple[str, ...]
    sources: tuple[str, ...]
    examples: Mapping[str, tuple[float, ...]]
    example_pga_g: float
    batched: bool
    distributed: bool = False

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.structure_inputs)

    def code_digest(self) -> str:
        """sha256 over the code of `sources`: any change of what it computes makes new data,
        a comment or docstring does not."""
        digest = hashlib.sha256()
        for module in self.sources:
            digest.update(module.encode())
            digest.update(_code(module).encode())
        return digest.hexdigest()


def _code(module: str) -> str:
    """The module's syntax tree without docstrings, as text."""
    spec = importlib.util.find_spec(module)
    tree = ast.parse(spec.loader.get_source(module))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False)


def get(name: str) -> Simulator:
    """The simulator registered as ``name``; ValueError listing the valid names otherwise."""
    if name not in REGISTRY:
        raise ValueError(f"unknown simulator {name!r}; valid choices: {', '.join(REGISTRY)}")
    return importlib.import_module(REGISTRY[name]).SIMULATOR


def in_batches(simulate: Callable[..., np.ndarray], ground_acceleration, dt, structure: dict,
               options: dict, batch_rows: int = 1000) -> Iterator[Result]:
    """The contract's iterator over a vectorised ``simulate(ground_acceleration [n, T], dt,
    **structure, **options) -> [n, T]``: ``batch_rows`` rows at a time (rows are independent, so
    the cut changes no number), every row "ok" (the dataset cache checks that they are finite).
    The structure inputs are checked at once, before any analysis."""
    ag, dt, structure = check_batch(ground_acceleration, dt, **structure)
    return _batches(simulate, ag, dt, structure, options, batch_rows)


def _batches(simulate, ag, dt, structure, options, batch_rows) -> Iterator[Result]:
    for start in range(0, len(ag), batch_rows):
        rows = slice(start, start + batch_rows)
        displacement = simulate(ag[rows], dt, **{k: v[rows] for k, v in structure.items()}, **options)
        for offset, row in enumerate(displacement):
            yield start + offset, row, "ok", ""


def mass_and_stiffness(mass, stiffness) -> np.ndarray:
    """``properties`` of an oscillator given by its mass and stiffness: [n, 2]."""
    return np.stack([np.asarray(mass, np.float64), np.asarray(stiffness, np.float64)], axis=-1).reshape(-1, 2)
