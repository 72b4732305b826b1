"""Case definitions: `configs/cases/<case>.yaml` read, validated and resolved into a `DatasetSpec`.

A case names its simulator (a built-in, a registered one or an import path, `mcgru.simulate.get`)
and its parameters, its PGAs (g), where its structures come from (`configs/structures/<source>.yaml`,
one table per split, and optionally the ``section`` settings of the simulator's model), its named
fixed structures, its presets and, for a simulator that declares a drift, the ``truncation_drift``
that ends every history's valid part. A preset picks, per split, the structures (``all`` or a
list of table row numbers ``no``) and the records (``all`` or the first n components of the
record split of `mcgru.data.groundmotions.load_split`), and may override ``pga_g`` and ``chunk_size``.
The shipped cases and the users' own (`mcgru.platform.resources.user_config_dirs`) are read alike.

`resolve` turns (case, preset, ground-motion set, fixed structure) into the exact list of
structures, records and PGAs per split that a dataset holds. Two variants change the splits:

* ``fixed_structure="baseline"``: every split uses that one structure with the split's records
  (the paper's GRU/LSTM baselines, Tables 6 and 12).
* ``ground_motion_set`` other than ``"farfield"``: an out-of-distribution test set, the case's
  test structures (or the fixed structure) x every record of that set (``"nearfield"`` = pulse +
  no-pulse). That dataset holds the test split only; training and validation keep using the
  far-field dataset (`mcgru.surrogate.datamodule.CaseDataModule` combines the two).

Everything here reads YAML only (and `load_split` in `resolve`): no torch, no simulation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import yaml

from mcgru import simulate
from mcgru.platform import resources


def _case_names() -> tuple[str, ...]:
    """The cases: one config file each in `configs/cases/` (shipped and the users'), the paper's
    in its order (``paper_case``), then the others by name."""
    def order(path: Path):
        try:  # a broken file is listed all the same: `load_case` says what is wrong with it
            return (yaml.safe_load(path.read_text()) or {}).get("paper_case", math.inf), path.stem
        except (yaml.YAMLError, AttributeError):
            return math.inf, path.stem

    return tuple(path.stem for path in sorted(resources.config_files("cases"), key=order))


CASES = _case_names()
PRESETS = ("paper", "quick", "smoke")
SPLITS = ("train", "val", "test")
GROUND_MOTION_SETS = ("farfield", "nearfield", "nearfield_pulse", "nearfield_no_pulse")
"""Record sets a dataset can test on; ``"nearfield"`` is pulse + no-pulse together."""


_SELECT_ALL = "all"
SECTION_KEY = "section"
"""Key of a structure source file that is not a table: the simulator's ``section`` settings."""


def check_choice(name: str, value, choices) -> None:
    """Raise ValueError naming ``name`` and the valid ``choices`` unless ``value`` is one of them."""
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; valid choices: {', '.join(map(str, choices))}")


def case_config_path(case: str) -> Path:
    check_choice("case", case, CASES)
    return resources.config_path("cases", f"{case}.yaml")


def structure_config_path(source: str) -> Path:
    return resources.config_path("structures", f"{source}.yaml")


def _fail(path: Path, key: str, problem: str):
    raise ValueError(f"{path}: {key}: {problem}")


def _check_selection(path, key, selection, valid_numbers=None):
    """``all``, a positive count (records) or a list of table row numbers (structures)."""
    if selection == _SELECT_ALL:
        return
    if valid_numbers is None:
        if isinstance(selection, bool) or not isinstance(selection, int) or selection < 1:
            _fail(path, key, f"must be 'all' or a count >= 1, got {selection!r}")
        return
    if not isinstance(selection, list) or not selection:
        _fail(path, key, f"must be 'all' or a non-empty list of table row numbers, got {selection!r}")
    unknown = [no for no in selection if no not in valid_numbers]
    if unknown:
        _fail(path, key, f"rows {unknown} are not in the table; valid: {min(valid_numbers)}..{max(valid_numbers)}")
    if len(set(selection)) != len(selection):
        _fail(path, key, f"lists a row twice: {selection}")


def _check_count(path, key, value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        _fail(path, key, f"must be an integer >= 1, got {value!r}")


def _check_pgas(path, key, pgas):
    if not isinstance(pgas, list) or not pgas or not all(
        isinstance(p, (int, float)) and not isinstance(p, bool) and p > 0 for p in pgas
    ):
        _fail(path, key, f"must be a non-empty list of PGAs > 0 in g, got {pgas!r}")
    if len(set(pgas)) != len(pgas):
        _fail(path, key, f"lists a PGA twice: {pgas}")


@functools.lru_cache(maxsize=None)
def load_structure_tables(source: str) -> dict[str, tuple[dict, ...]]:
    """`configs/structures/<source>.yaml` -> {table name: rows}, each row with ``no`` added.

    Rows are numbered by position from 1, as the paper's tables (a YAML key ``no`` would read
    as the boolean False, so the files do not carry the number as a key).
    """
    tables = dict(_structure_source(source))
    tables.pop(SECTION_KEY, None)
    path = structure_config_path(source)
    checked = {}
    for table, rows in tables.items():
        if not isinstance(rows, list) or not rows:
            _fail(path, table, "must be a non-empty list of structures")
        if not all(isinstance(row, dict) for row in rows):
            _fail(path, table, "every row must be a mapping")
        checked[table] = tuple({**row, "no": number} for number, row in enumerate(rows, start=1))
    return checked


@functools.lru_cache(maxsize=None)
def _structure_source(source: str) -> dict:
    path = structure_config_path(source)
    if not path.is_file():
        raise ValueError(f"structure source {source!r} has no file {path}")
    return yaml.safe_load(path.read_text()) or {}


def structure_section(source: str) -> dict | None:
    """The ``section`` settings of a structure source (None when it has none)."""
    section = _structure_source(source).get(SECTION_KEY)
    if section is not None and not isinstance(section, dict):
        _fail(structure_config_path(source), SECTION_KEY, "must be a mapping of section settings")
    return section


def simulator_name(case: str) -> str:
    """How the case names its simulator (``simulator.name``: a name or an import path)."""
    return load_case(case)["simulator"]["name"]


def signature(case: str) -> simulate.Signature:
    """The `mcgru.simulate.Signature` of the case's simulator, named as the case names it, with
    the model options of the case (what its features were derived with)."""
    simulator = simulate.get(simulator_name(case))
    options = {k: v for k, v in simulator_options(case).items() if k in simulator.model_options}
    return dataclasses.replace(simulator.signature(options), simulator=simulator_name(case))


def simulator_options(case: str) -> dict:
    """Keyword arguments of the case's simulator: ``simulator.params`` of the case and the
    ``section`` of its structure source (when it has one)."""
    config = load_case(case)
    section = structure_section(config["structures"]["source"])
    return {**(config["simulator"].get("params") or {}), **({"section": section} if section else {})}


@functools.lru_cache(maxsize=None)
def load_case(case: str) -> dict:
    """Read and validate `configs/cases/<case>.yaml`; raises ValueError naming file and key.

    Returns the YAML as a dict with keys simulator {name, params}, pga_g, structures {source,
    tables {split: table}}, fixed_structures {name: structure id "table/no"}, chunk_size,
    presets {preset: {structures {split: selection}, records {split: selection}, pga_g?}} (some
    of `PRESETS`) and optionally paper_case, truncation_drift (a drift ratio; simulators that
    declare a drift only) and damage_states (a list of {name, drift, source}, the peak drifts
    `mcgru fragility` fits curves to; `_check_damage_states`).
    """
    path = case_config_path(case)
    config = yaml.safe_load(path.read_text()) or {}
    required = ("simulator", "pga_g", "structures", "fixed_structures", "chunk_size", "presets")
    optional = ("paper_case", "truncation_drift", "damage_states")
    for key in required:
        if key not in config:
            _fail(path, key, "missing")
    unknown = set(config) - set(required) - set(optional)
    if unknown:
        _fail(path, ", ".join(sorted(unknown)), f"unknown keys; valid: {', '.join(required + optional)}")
    simulator = config["simulator"]
    if not isinstance(simulator, dict) or not (
            simulator.get("name") in simulate.names() or simulate.is_import_path(simulator.get("name"))):
        _fail(path, "simulator.name", f"{(simulator or {}).get('name')!r} must be one of "
              f"{', '.join(simulate.names())} or an import path package.module:NAME")
    if not isinstance(simulator.get("params", {}), dict):
        _fail(path, "simulator.params", "must be a mapping of keyword arguments")
    _check_pgas(path, "pga_g", config["pga_g"])
    _check_count(path, "chunk_size", config["chunk_size"])

    source = config["structures"].get("source")
    tables = load_structure_tables(source)
    split_tables = config["structures"].get("tables") or {}
    for split in SPLITS:
        if split_tables.get(split) not in tables:
            _fail(path, f"structures.tables.{split}", f"must name a table of {source}: {', '.join(tables)}")
    numbers = {split: {row["no"] for row in tables[split_tables[split]]} for split in SPLITS}
    if "truncation_drift" in config:
        drift = config["truncation_drift"]
        collapse = (simulator.get("params") or {}).get("collapse_drift", drift)
        if isinstance(drift, bool) or not isinstance(drift, (int, float)) or not 0 < drift <= collapse:
            _fail(path, "truncation_drift", f"must be a drift ratio in (0, collapse_drift = {collapse}], got {drift!r}")
        if not simulate.get(simulator["name"]).drifts:
            _fail(path, "truncation_drift", f"needs a simulator that declares a drift; {simulator['name']} does not")

    if "damage_states" in config:
        _check_damage_states(path, config["damage_states"], config.get("truncation_drift"))
    for name, structure_id in (config["fixed_structures"] or {}).items():
        table, _, no = str(structure_id).partition("/")
        if table not in tables or not no.isdigit() or int(no) not in {r["no"] for r in tables[table]}:
            _fail(path, f"fixed_structures.{name}", f"{structure_id!r} is not a structure 'table/no' of {source}")

    presets = config["presets"]
    if not isinstance(presets, dict) or not presets or set(presets) - set(PRESETS):
        _fail(path, "presets", f"must define some of {', '.join(PRESETS)}, got {presets!r}")
    for preset, entry in presets.items():
        for part in ("structures", "records"):
            if not isinstance(entry.get(part), dict) or set(entry[part]) != set(SPLITS):
                _fail(path, f"presets.{preset}.{part}", f"must give a selection for each of {', '.join(SPLITS)}")
        for split in SPLITS:
            _check_selection(path, f"presets.{preset}.structures.{split}", entry["structures"][split], numbers[split])
            _check_selection(path, f"presets.{preset}.records.{split}", entry["records"][split])
        if "pga_g" in entry:
            _check_pgas(path, f"presets.{preset}.pga_g", entry["pga_g"])
        if "chunk_size" in entry:
            _check_count(path, f"presets.{preset}.chunk_size", entry["chunk_size"])
    return config


def _check_damage_states(path: Path, states, truncation_drift) -> None:
    """``damage_states``: a list of {name, drift, source}, drifts rising, each a ratio in (0,
    truncation_drift] (past it the simulator's history is not kept), names distinct."""
    if not isinstance(states, list) or not states:
        _fail(path, "damage_states", "must be a non-empty list of {name, drift, source}")
    if truncation_drift is None:
        _fail(path, "damage_states", "needs the case's truncation_drift (the largest drift a state may have)")
    for i, state in enumerate(states):
        if not isinstance(state, dict) or set(state) != {"name", "drift", "source"}:
            _fail(path, f"damage_states[{i}]", f"must have exactly the keys name, drift, source; got {state!r}")
        drift = state["drift"]
        if isinstance(drift, bool) or not isinstance(drift, (int, float)) or not 0 < drift <= truncation_drift:
            _fail(path, f"damage_states[{i}].drift", f"must be a drift ratio in (0, truncation_drift = "
                  f"{truncation_drift}], got {drift!r}")
    drifts, names = [s["drift"] for s in states], [str(s["name"]) for s in states]
    if drifts != sorted(set(drifts)):
        _fail(path, "damage_states", f"drifts must rise from state to state, got {drifts}")
    if len(set(names)) != len(names):
        _fail(path, "damage_states", f"names a state twice: {names}")


def fixed_structure_names(case: str) -> tuple[str, ...]:
    return tuple(load_case(case)["fixed_structures"] or ())


def check_request(case: str, preset: str, ground_motion_set: str = "farfield", fixed_structure: str | None = None):
    """Validate the names of a dataset request (cheap: YAML only); ValueError lists valid choices."""
    check_choice("case", case, CASES)
    check_choice("preset", preset, PRESETS)
    check_choice(f"preset of case {case}", preset, tuple(load_case(case)["presets"]))
    check_choice("ground-motion set", ground_motion_set, GROUND_MOTION_SETS)
    if fixed_structure is not None:
        names = fixed_structure_names(case)
        if fixed_structure not in names:
            raise ValueError(
                f"unknown fixed structure {fixed_structure!r} for case {case}; "
                f"valid choices: {', '.join(names) or '(none)'}"
            )


def record_sets(ground_motion_set: str) -> tuple[str, ...]:
    """`mcgru.data.groundmotions` set names behind a ground-motion set of `GROUND_MOTION_SETS`."""
    check_choice("ground-motion set", ground_motion_set, GROUND_MOTION_SETS)
    if ground_motion_set == "nearfield":
        return ("nearfield_pulse", "nearfield_no_pulse")
    return (ground_motion_set,)


def variant_name(ground_motion_set: str = "farfield", fixed_structure: str | None = None) -> str:
    """File-name tag of a dataset variant: "" (the case itself), "baseline", "nearfield", ..."""
    parts = [fixed_structure] if fixed_structure else []
    if ground_motion_set != "farfield":
        parts.append(ground_motion_set)
    return "-".join(parts)


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Everything that generates one dataset, resolved from a case config.

    structures: one dict per structure, ``id`` ("table1/3") plus the simulator's inputs by name
        (SDOF cases: ``mass`` kg, ``stiffness`` N/m; the column: ``height`` m, ``axial_ratio``).
    records: ground-motion ids ("farfield/12a") of every split, in split order.
    splits: {split: {"structures": indices into structures, "records": indices into records}};
        a split's samples are all (structure, record, PGA) of those lists.
    pga_g: PGAs (g); dt (s) and n_steps of the records; chunk_size: analyses per saved chunk
        (how a build is cut for resuming; not part of what generates the data).
    truncation_drift: |drift| (the simulator's drift response / its length input) past which a
        history's valid part ends, or None (SDOF cases: every step valid).
    """

    case: str
    preset: str
    variant: str
    simulator: str
    simulator_params: dict
    pga_g: tuple[float, ...]
    dt: float
    n_steps: int
    structures: tuple[dict, ...]
    records: tuple[str, ...]
    splits: dict
    chunk_size: int
    truncation_drift: float | None = None

    def generating_inputs(self) -> dict:
        """The JSON-able content that determines the data (hashed by `mcgru.data.cache`)."""
        truncation = {} if self.truncation_drift is None else {"truncation_drift": self.truncation_drift}
        return {**truncation,
            "simulator": self.simulator,
            "simulator_params": self.simulator_params,
            "pga_g": list(self.pga_g),
            "dt": self.dt,
            "n_steps": self.n_steps,
            "structures": list(self.structures),
            "records": list(self.records),
            "splits": {s: {k: list(v) for k, v in self.splits[s].items()} for s in SPLITS},
        }

    def sample_counts(self) -> dict[str, int]:
        """Samples per split = structures x records x PGAs."""
        return {
            s: len(self.splits[s]["structures"]) * len(self.splits[s]["records"]) * len(self.pga_g)
            for s in SPLITS
        }

    def simulator_contract(self) -> simulate.Simulator:
        return simulate.get(self.simulator)


def _select(items: list, selection, key=None) -> list:
    if selection == _SELECT_ALL:
        return list(items)
    if isinstance(selection, int):
        return list(items[:selection])
    by_key = {key(item): item for item in items}
    return [by_key[k] for k in selection]


def _structure_entry(source_table: str, row: dict, simulator: str, path: Path) -> dict:
    """``id`` ("table/no") and the simulator's inputs, read from their table columns and checked
    against their bounds (ValueError naming the file, the row and the input)."""
    entry = {"id": f"{source_table}/{row['no']}"}
    for item in simulate.get(simulator).inputs:
        if item.table_column not in row:
            _fail(path, f"{source_table} row {row['no']}", f"has no column {item.table_column!r} "
                  f"(input {item.name}, {item.unit}); it has {', '.join(k for k in row if k != 'no')}")
        try:
            entry[item.name] = item.check(row[item.table_column])
        except (TypeError, ValueError) as err:
            _fail(path, f"{source_table} row {row['no']}", str(err))
    return entry


def resolve(
    case: str, preset: str = "paper", *, ground_motion_set: str = "farfield", fixed_structure: str | None = None
) -> DatasetSpec:
    """Resolve a dataset request into a `DatasetSpec` (validates names first)."""
    check_request(case, preset, ground_motion_set, fixed_structure)
    from mcgru.data import groundmotions

    config = load_case(case)
    entry = config["presets"][preset]
    simulator = config["simulator"]["name"]
    source = config["structures"]["source"]
    tables = load_structure_tables(source)
    path = structure_config_path(source)

    def structure_rows(split):
        if fixed_structure is not None:
            table, _, no = config["fixed_structures"][fixed_structure].partition("/")
            return [_structure_entry(table, r, simulator, path) for r in tables[table] if r["no"] == int(no)]
        table = config["structures"]["tables"][split]
        rows = _select(list(tables[table]), entry["structures"][split], key=lambda r: r["no"])
        return [_structure_entry(table, r, simulator, path) for r in rows]

    if ground_motion_set == "farfield":
        split_ids = groundmotions.load_split("farfield")
        split_records = {s: _select(split_ids[s], entry["records"][s]) for s in SPLITS}
        split_structures = {s: structure_rows(s) for s in SPLITS}
    else:  # out-of-distribution test split only (see the module docstring)
        ids = [i for name in record_sets(ground_motion_set) for i in groundmotions.load_set(name).ids]
        split_records = {"train": [], "val": [], "test": _select(ids, entry["records"]["test"])}
        split_structures = {"train": [], "val": [], "test": structure_rows("test")}

    structures, structure_index = [], {}
    records, record_index = [], {}
    splits = {}
    for split in SPLITS:
        s_idx = []
        for s in split_structures[split]:
            if s["id"] not in structure_index:
                structure_index[s["id"]] = len(structures)
                structures.append(s)
            s_idx.append(structure_index[s["id"]])
        r_idx = []
        for r in split_records[split]:
            if r not in record_index:
                record_index[r] = len(records)
                records.append(r)
            r_idx.append(record_index[r])
        splits[split] = {"structures": tuple(s_idx), "records": tuple(r_idx)}

    return DatasetSpec(
        case=case,
        preset=preset,
        variant=variant_name(ground_motion_set, fixed_structure),
        simulator=simulator,
        simulator_params=simulator_options(case),
        pga_g=tuple(float(p) for p in entry.get("pga_g", config["pga_g"])),
        dt=float(groundmotions.DT),
        n_steps=int(groundmotions.N_STEPS),
        structures=tuple(structures),
        records=tuple(records),
        splits=splits,
        chunk_size=int(entry.get("chunk_size", config["chunk_size"])),
        truncation_drift=None if "truncation_drift" not in config else float(config["truncation_drift"]),
    )
