"""Structural simulators behind one contract: ground acceleration [n, T] (m/s²) and a structure
per row in, response histories out, SI units throughout.

- `mcgru.simulate.linear`: linear SDOF, paper eq. (7), exact for piecewise-linear excitation.
- `mcgru.simulate.bouc_wen`: Bouc-Wen hysteretic SDOF, paper eq. (11)-(12), RK4 with sub-steps.
- `mcgru.simulate.column`: OpenSees RC column (Ang et al. 1981 No. 3), run in worker processes
  (`mcgru.simulate.runner`, the runner of every simulator whose analyses are processes).
- `mcgru.simulate.frame`: OpenSees 3-storey RC moment frame (case 4, not in the paper; docs/frame.md),
  the same runner.

Each module publishes a `Simulator` as ``SIMULATOR``: what it takes and gives by name and unit
(`mcgru.simulate.signature`: inputs, network features, responses, drift) and its functions. `get`
finds one by the name a case config gives: a built-in (`BUILT_IN`), one that an installed package
registers under the entry-point group `ENTRY_POINT_GROUP`, or an import path
``package.module:NAME`` (docs/adding-a-case.md); only that module is imported (so OpenSees loads
only with the column and the frame). Inputs are validated by `mcgru.simulate._inputs.check_batch`.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import importlib
import importlib.metadata
import importlib.util
from collections.abc import Callable, Iterator, Mapping

import numpy as np

from mcgru.simulate._inputs import check_batch
from mcgru.simulate.signature import Drift, Feature, Input, Response, Signature

STATUSES = ("ok", "collapsed", "failed", "timeout")
"""Outcome of one analysis: "ok" (integrated to its end), "collapsed" (the drift passed the
collapse limit: the history up to there is kept), "failed" (no convergence), "timeout"."""

BUILT_IN = {
    "linear": "mcgru.simulate.linear",
    "bouc_wen": "mcgru.simulate.bouc_wen",
    "column": "mcgru.simulate.column",
    "frame": "mcgru.simulate.frame",
}
"""The built-in simulators (the paper's cases and the frame): name (a case config's
``simulator.name``) -> module publishing ``SIMULATOR``."""

ENTRY_POINT_GROUP = "mcgru.simulators"
"""Entry-point group under which an installed package registers its simulators
(``name = "package.module:SIMULATOR"``)."""

Result = tuple[int, np.ndarray, str, str]
"""(row index, responses [T, R] ([T] for one response), status in `STATUSES`, reason: why not ok,
"" if nothing to say)."""


@dataclasses.dataclass(frozen=True)
class Simulator:
    """The contract every simulator meets.

    Attributes:
        name: how cases name it (its key in `BUILT_IN` or its entry point's name).
        inputs: the per-structure keyword arguments of ``simulate_iter`` and ``derive``, each an
            array [n] in its unit (`Input`: name, unit, bounds, structure-table column).
        features: what the network is fed about a structure (`Feature`: name, unit, scaling).
        responses: the histories each analysis gives (`Response`: name, unit), in order.
        drift: which response (less the one below it) divided by which length input is a
            drift (`Drift`): one, several (a frame's storeys: the largest counts) or None.
        simulate_iter: ``(ground_acceleration [n, T], dt, **inputs, **options)`` -> an iterator
            of `Result`, exactly one per row, in any order; inputs are checked (ValueError naming
            the argument) before any analysis runs.
        derive: ``(**inputs, **model options)`` -> features [n, F], in the order of ``features``.
        sources: modules whose code makes the numbers: their code (without comments and
            docstrings) enters every dataset hash through `code_digest`.
        model_options: the keyword options that change ``derive`` too (not only the analysis),
            passed to both.
        examples: typical structures ({input: [n]}) and a PGA (g) for benchmarks.
        batched: one ``simulate_iter`` computes many rows at once (the SDOF oscillators); False
            when every analysis is a process of its own (the column).
        distributed: ``simulate_iter`` takes ``scheduler=`` (a Dask distributed scheduler's
            address or client) and runs its analyses on that cluster (`mcgru.simulate.runner`);
            the vectorised simulators run in the calling process.
    """

    name: str
    inputs: tuple[Input, ...]
    features: tuple[Feature, ...]
    responses: tuple[Response, ...]
    simulate_iter: Callable[..., Iterator[Result]]
    derive: Callable[..., np.ndarray]
    sources: tuple[str, ...]
    drift: Drift | tuple[Drift, ...] | None = None
    model_options: tuple[str, ...] = ()
    examples: Mapping[str, tuple[float, ...]] = dataclasses.field(default_factory=dict)
    example_pga_g: float = 0.5
    batched: bool = True
    distributed: bool = False

    def __post_init__(self):
        self.signature()  # names, units and the drifts checked when the simulator is made

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.inputs)

    def signature(self, model_options: Mapping | None = None) -> Signature:
        """Its `Signature`, with the model options (plain containers) its features depend on."""
        return Signature(self.name, tuple(self.inputs), tuple(self.features), tuple(self.responses), self.drifts,
                         dict(model_options or {}))

    @property
    def drifts(self) -> tuple[Drift, ...]:
        """The declared drifts as a tuple (none, one or several)."""
        return () if self.drift is None else (self.drift,) if isinstance(self.drift, Drift) else tuple(self.drift)

    def features_of(self, inputs: Mapping[str, np.ndarray], options: Mapping) -> np.ndarray:
        """[n, F] float64 features of structures {input: [n]} (``options``: the case's simulator
        options, of which the `model_options` are passed); ValueError if ``derive`` gives
        another shape."""
        n = len(next(iter(inputs.values()))) if inputs else 0
        if n == 0:
            return np.zeros((0, len(self.features)))
        features = np.asarray(self.derive(**inputs, **{k: v for k, v in options.items() if k in self.model_options}),
                              dtype=np.float64)
        if features.shape != (n, len(self.features)):
            raise ValueError(f"simulator {self.name}: derive returned shape {features.shape}, not "
                             f"[{n}, {len(self.features)}] ({', '.join(f.name for f in self.features)})")
        return features

    def as_responses(self, row, status: str, n_steps: int) -> np.ndarray:
        """One analysis' responses as float64 [T, R]: [T] is the one response (or, for an analysis
        that failed or timed out, NaN for all); ValueError naming the simulator for any other
        shape."""
        n_responses = len(self.responses)
        array = np.asarray(row, dtype=np.float64)
        if array.shape == (n_steps,) and (n_responses == 1 or status not in ("ok", "collapsed")):
            array = np.repeat(array[:, None], n_responses, axis=1)
        if array.shape != (n_steps, n_responses):
            raise ValueError(f"simulator {self.name} gave responses of shape {array.shape} for one analysis, "
                             f"not [{n_steps}, {n_responses}] ({', '.join(r.name for r in self.responses)})")
        return array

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


@functools.cache
def entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    """The simulators installed packages register under `ENTRY_POINT_GROUP`, by name."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def names() -> tuple[str, ...]:
    """The simulators known by name: built-in, then registered by installed packages."""
    return (*BUILT_IN, *(name for name in entry_points() if name not in BUILT_IN))


def is_import_path(name: str) -> bool:
    """``package.module:NAME``: a simulator named by where it is."""
    module, sep, attribute = str(name).partition(":")
    return bool(sep) and all(part.isidentifier() for part in (*module.split("."), attribute))


def get(name: str) -> Simulator:
    """The simulator a case names: built-in, registered (entry point) or ``package.module:NAME``.

    Raises:
        ValueError: one line naming ``name``, why it cannot be used (unknown, the import error,
            not a `Simulator`) and the valid choices.
    """
    if name in BUILT_IN:
        return importlib.import_module(BUILT_IN[name]).SIMULATOR
    if name not in entry_points() and not is_import_path(name):
        raise ValueError(f"unknown simulator {name!r}; valid choices: {', '.join(names())}, or an import "
                         "path package.module:NAME")
    try:
        if name in entry_points():
            loaded = entry_points()[name].load()
        else:
            module, _, attribute = name.partition(":")
            loaded = getattr(importlib.import_module(module), attribute)
    except Exception as err:  # any failure of someone else's module: one line saying which
        message = str(err).splitlines()[0] if str(err) else ""
        raise ValueError(f"simulator {name!r} cannot be loaded: {type(err).__name__}: {message}") from None
    if not isinstance(loaded, Simulator):
        raise ValueError(f"simulator {name!r} is a {type(loaded).__name__}, not an mcgru.simulate.Simulator")
    return loaded


def in_batches(simulate: Callable[..., np.ndarray], ground_acceleration, dt, structure: dict,
               options: dict, batch_rows: int = 1000) -> Iterator[Result]:
    """The contract's iterator over a vectorised ``simulate(ground_acceleration [n, T], dt,
    **structure, **options) -> [n, T] or [n, T, R]``: ``batch_rows`` rows at a time (rows are
    independent, so the cut changes no number), every row "ok" (the dataset cache checks that
    they are finite). The structure inputs are checked at once, before any analysis."""
    ag, dt, structure = check_batch(ground_acceleration, dt, **structure)
    return _batches(simulate, ag, dt, structure, options, batch_rows)


def _batches(simulate, ag, dt, structure, options, batch_rows) -> Iterator[Result]:
    for start in range(0, len(ag), batch_rows):
        rows = slice(start, start + batch_rows)
        responses = simulate(ag[rows], dt, **{k: v[rows] for k, v in structure.items()}, **options)
        for offset, row in enumerate(responses):
            yield start + offset, row, "ok", ""


__all__ = ["BUILT_IN", "ENTRY_POINT_GROUP", "STATUSES", "Drift", "Feature", "Input", "Response", "Result",
           "Signature", "Simulator", "get", "in_batches", "is_import_path", "names"]
