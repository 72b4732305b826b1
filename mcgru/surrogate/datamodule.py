"""The one LightningDataModule of every case: batches of (ground motion, structure) -> response.

A sample is an index triple (structure, record, PGA) into arrays held once per split file:
the unit-PGA records [n_gm, T] and the structures' features [n_s, F]; only the responses
[N, T, R] are per sample (each is distinct). F, R and their names and units are the simulator's
(`signature`, the case's declaration, which the dataset file must match). A ground motion is scaled
to its PGA when a sample is read.
Every analysis with a valid history is a sample: "ok" ones and, for the column, "collapsed"
ones, each valid up to its ``valid_steps`` (the first step past the case's truncation drift,
see `mcgru.data.cache`). "failed" and "timeout" analyses are left out, with a logged count;
`mcgru.data.cache.summarize` reports every outcome per structure.

Batch (default collate of `CaseDataset` items), normalised by `Scalers` fitted on the
training split only (on the valid steps):
``ground_motion`` [B, T, 1], ``structure`` [B, F] (the features), ``response`` [B, T, R]
float32 (0 on invalid steps); ``mask`` [B, T, 1] bool, True on the valid steps of every
response (all True for SDOF cases); ``structure_id`` [B] and ``record_id`` [B] long (the ``structure_id`` /
``record_id`` keys of `structure_table` / `record_table` of the batch's split); ``pga`` [B]
float32 in g; ``status`` [B] long, the code of the analysis' outcome in
`mcgru.data.cache.STATUS`; ``drift_length`` [B, D] float32, the length input of each of the
simulator's drifts (`mcgru.simulate.Signature.drift_histories`); ``truncation_drift`` [B]
float32, the drift ratio past which a history is truncated (inf without one).
"""

from __future__ import annotations

import json
import logging

import h5py
import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from mcgru import simulate
from mcgru.config import DataConfig, section
from mcgru.data import cases
from mcgru.data.cache import KEPT_STATUS, STATUS, build_dataset
from mcgru.data.cases import SPLITS
from mcgru.data.scaling import Scalers

logger = logging.getLogger(__name__)


class CaseDataset(Dataset):
    """One split: samples = ``cells`` [N, 3] (structure, record, PGA) into shared arrays.

    Args:
        records: [n_gm, T] float32 ground motions at PGA 1 g, divided by the ground-motion scale.
        structures: [n_s, F] float32 normalised features.
        pga_g: [n_pga] PGAs (g).
        cells: [N, 3] index triples.
        responses: [N, T, R] float32 normalised responses of each triple, 0 after its valid steps.
        valid_steps: [N] number of valid leading steps of each sample.
        status: [N] outcome codes (`mcgru.data.cache.STATUS`).
        drift_lengths: [n_s, D] float32 the length input of each declared drift (m), per structure.
        truncation_drift: the case's truncation drift (a ratio), inf where it has none.
        inputs: [n_s, I] float32 the simulator's inputs of each structure, in their units.
    """

    def __init__(self, records, structures, pga_g, cells, responses, valid_steps, status,
                 drift_lengths, truncation_drift: float, inputs):
        self.records, self.structures, self.pga_g = records, structures, np.asarray(pga_g, np.float32)
        self.inputs = inputs
        self.drift_lengths, self.truncation_drift = drift_lengths, torch.tensor(truncation_drift, dtype=torch.float32)
        self.cells, self.responses = cells, responses
        self.valid_steps, self.status = valid_steps, status
        self._steps = torch.arange(responses.shape[1])

    def __len__(self) -> int:
        return len(self.cells)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, r, p = (int(i) for i in self.cells[index])
        pga = self.pga_g[p]
        return {
            "ground_motion": torch.from_numpy(self.records[r] * pga)[:, None],  # [T, 1]
            "structure": torch.from_numpy(self.structures[s]),  # [F]
            "response": torch.from_numpy(self.responses[index]),  # [T, R]
            "mask": (self._steps < int(self.valid_steps[index]))[:, None],  # [T, 1]
            "status": torch.tensor(int(self.status[index]), dtype=torch.long),
            "structure_id": torch.tensor(s, dtype=torch.long),
            "record_id": torch.tensor(r, dtype=torch.long),
            "pga": torch.tensor(pga, dtype=torch.float32),
            "drift_length": torch.from_numpy(self.drift_lengths[s]),  # [D]
            "inputs": torch.from_numpy(self.inputs[s]),  # [I]
            "truncation_drift": self.truncation_drift,
        }


def _read_split(path, split: str) -> dict:
    """Arrays of one split of a dataset file; analyses with a valid history are kept."""
    with h5py.File(path, "r") as f:
        status = f[split]["status"][...]
        ok = np.isin(status, [STATUS.index(name) for name in KEPT_STATUS])
        return {
            "path": path,
            "records": f["ground_motions"][...],
            "record_ids": list(f["record_ids"].asstr()[...]),
            "record_metadata": json.loads(f.attrs["record_metadata"]),
            "signature": simulate.Signature.from_dict(json.loads(f.attrs["signature"])),
            "structures": f["structures"][...],
            "structure_ids": list(f["structure_ids"].asstr()[...]),
            "inputs": {name: d[...] for name, d in f["inputs"].items()},
            "pga_g": f["pga_g"][...],
            "cells": f[split]["cells"][...][ok],
            "responses": f[split]["responses"][...][ok],
            "valid_steps": f[split]["valid_steps"][...][ok],
            "status": status[ok],
            "excluded": int(np.sum(~ok)),
            "truncation_drift": float(f.attrs["truncation_drift"]) if "truncation_drift" in f.attrs else None,
            "dt": float(f.attrs["dt"]),
            "n_steps": int(f.attrs["n_steps"]),
        }


def _drift_lengths(split: dict) -> np.ndarray:
    """[n_s, D] float32: per structure the length input of each of the simulator's drifts."""
    lengths = [split["inputs"][drift.length] for drift in split["signature"].drifts]
    return (np.stack(lengths, axis=1).astype(np.float32) if lengths
            else np.zeros((len(split["structures"]), 0), np.float32))


class CaseDataModule(pl.LightningDataModule):
    """Train / val / test loaders of a case's cached dataset (built in `prepare_data`).

    Args:
        case: one of `mcgru.data.CASES`.
        data: the `data` section (`mcgru.config.DataConfig`: preset, batch_size, num_workers,
            data_dir, ground_motion_set, fixed_structure, structure_scaling (None: each feature
            as the simulator declares it), ...); keyword
            ``fields`` replace its fields (``CaseDataModule("linear", preset="smoke")``).
            ``ground_motion_set`` other than "farfield" makes the test split the case's test
            structures x all records of that set (train/val stay far-field); ``fixed_structure``
            puts one structure in every split (the paper's GRU/LSTM baselines).
        seed: seed of the training loader's shuffling.
        scalers: a `Scalers` or its state dict (from a trained module) instead of fitting.
        batch_per_process: the samples each loader's batch holds (default: ``data.batch_size``,
            the effective batch, which a training over several processes splits,
            `mcgru.training.processes`).
    """

    def __init__(self, case: str, data: DataConfig | None = None, *, seed: int = 0, scalers=None,
                 batch_per_process: int | None = None, **fields):
        super().__init__()
        if data is None or fields:  # a config's section is valid already
            data = section(DataConfig, {**(data or DataConfig()).model_dump(), **fields})
        cases.check_request(case, data.preset, data.ground_motion_set, data.fixed_structure)
        self.case, self.data, self.seed = case, data, seed
        self.batch_per_process = data.batch_size if batch_per_process is None else batch_per_process
        self.signature = cases.signature(case)
        self._given_scalers = None if scalers is None else (
            scalers if isinstance(scalers, Scalers) else Scalers.from_state(scalers))
        self._splits: dict[str, dict] = {}
        self._datasets: dict[str, CaseDataset] = {}
        self.dataset_path = self.test_dataset_path = None
        self.fitted_scalers: Scalers | None = None

    @property
    def preset(self) -> str:
        return self.data.preset

    def _build(self, ground_motion_set: str):
        return build_dataset(self.case, self.preset, data_dir=self.data.data_dir, ground_motion_set=ground_motion_set,
                             fixed_structure=self.data.fixed_structure)

    def prepare_data(self) -> None:
        """Build (or find) the dataset files; Lightning calls this on one process."""
        self._build("farfield")
        if self.data.ground_motion_set != "farfield":
            self._build(self.data.ground_motion_set)

    def setup(self, stage: str | None = None) -> None:
        """Open the dataset(s), load every split and fit the scalers on the training split."""
        if self._datasets:
            return
        self.dataset_path = self._build("farfield")  # found at once after prepare_data
        self.test_dataset_path = (self.dataset_path if self.data.ground_motion_set == "farfield"
                                  else self._build(self.data.ground_motion_set))
        for split in SPLITS:
            self._splits[split] = _read_split(self.test_dataset_path if split == "test" else self.dataset_path, split)
            if not self._splits[split]["signature"].same_quantities(self.signature):
                raise ValueError(f"the dataset {self._splits[split]['path']} holds "
                                 f"{self._splits[split]['signature'].to_dict()} but case {self.case} declares "
                                 f"{self.signature.to_dict()}: delete the file to build it again")
            if self._splits[split]["excluded"]:
                logger.warning("%s %s: %d %s analyses failed or timed out and are excluded",
                               self.case, self.preset, self._splits[split]["excluded"], split)
        train = self._splits["train"]
        if self._given_scalers is None and not len(train["cells"]):
            raise ValueError(f"{self.dataset_path} has no training sample to fit the scalers on "
                             f"(see its summary: {self.dataset_path}.summary.json)")
        if self._given_scalers is not None:
            self.fitted_scalers = self._given_scalers
        else:
            peaks = (np.max(np.abs(train["records"]), axis=1)[train["cells"][:, 1]]
                     * train["pga_g"][train["cells"][:, 2]])
            scalings = [self.data.structure_scaling or f.scaling for f in self.signature.features]
            self.fitted_scalers = Scalers.fit(peaks, train["structures"][np.unique(train["cells"][:, 0])],
                                              train["responses"], structure_log=[s == "log" for s in scalings])
        sc = self.fitted_scalers
        for split, data in self._splits.items():
            self._datasets[split] = CaseDataset(
                records=sc.normalize("ground_motion", data["records"]).astype(np.float32),
                structures=sc.normalize("structure", data["structures"]).astype(np.float32),
                pga_g=data["pga_g"],
                cells=data["cells"],
                responses=np.nan_to_num(sc.normalize("response", data.pop("responses")).astype(np.float32)),
                valid_steps=data["valid_steps"],
                status=data["status"],
                drift_lengths=_drift_lengths(data),
                truncation_drift=np.inf if data["truncation_drift"] is None else data["truncation_drift"],
                inputs=np.stack([data["inputs"][name] for name in self.signature.input_names], 1).astype(np.float32),
            )  # the physical responses are dropped: one copy per sample in memory

    def train_ranges(self) -> dict:
        """[min, max] of the training split: {"inputs": {name: [min, max]}, "features": {name:
        [min, max]}, "pga": [min, max] (g)}, in the units of the `signature`."""
        data = self._split_data("train")
        used = np.unique(data["cells"][:, 0])
        pgas = data["pga_g"][np.unique(data["cells"][:, 2])]

        def span(values):
            return [float(np.min(values[used])), float(np.max(values[used]))]

        return {"inputs": {name: span(data["inputs"][name]) for name in self.signature.input_names},
                "features": {name: span(data["structures"][:, i])
                             for i, name in enumerate(self.signature.feature_names)},
                "pga": [float(np.min(pgas)), float(np.max(pgas))]}

    @property
    def scalers(self) -> dict[str, torch.Tensor]:
        """The fitted (or given) scalers as plain tensors, for checkpoints."""
        self._require_setup()
        return self.fitted_scalers.state_dict()

    @property
    def dt(self) -> float:
        self._require_setup()
        return self._splits["train"]["dt"]

    @property
    def n_steps(self) -> int:
        self._require_setup()
        return self._splits["train"]["n_steps"]

    @property
    def truncation_drift(self) -> float | None:
        """|drift| past which a history's valid part ends (column), None without one."""
        self._require_setup()
        return self._splits["test"]["truncation_drift"]

    def excluded(self, split: str) -> int:
        """Analyses of ``split`` left out because they failed or timed out."""
        self._require_setup()
        return self._splits[split]["excluded"]

    def dataset(self, split: str) -> CaseDataset:
        self._split_data(split)
        return self._datasets[split]

    def _split_data(self, split: str) -> dict:
        self._require_setup()
        cases.check_choice("split", split, SPLITS)
        return self._splits[split]

    def _require_setup(self):
        if not self._datasets:
            raise RuntimeError("call setup() first")

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        generator = torch.Generator().manual_seed(self.seed) if shuffle else None
        return DataLoader(self.dataset(split), batch_size=self.batch_per_process, shuffle=shuffle, generator=generator,
                          num_workers=self.data.num_workers, persistent_workers=self.data.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def structure_table(self, split: str) -> list[dict]:
        """Structures of ``split``: structure_id, name, label (its inputs with their units), the
        simulator's inputs and the network's features by name (an input and a feature of one
        name are one quantity)."""
        data = self._split_data(split)
        signature = self.signature
        rows = []
        for s in dict.fromkeys(data["cells"][:, 0].tolist()):
            inputs = {name: float(values[s]) for name, values in data["inputs"].items()}
            rows.append({"structure_id": s, "name": data["structure_ids"][s], "label": signature.label(inputs),
                         **inputs, **{name: float(data["structures"][s, i])
                                      for i, name in enumerate(signature.feature_names)}})
        return rows

    def record_table(self, split: str) -> list[dict]:
        """Records of ``split``: record_id, name ("farfield/12a"), their metadata (earthquake,
        station, ...; the FEMA P695 record ID as fema_record_id, None for user records) and
        pga_g, the PGAs (g) the split uses them at."""
        data = self._split_data(split)
        rows = []
        for r in dict.fromkeys(data["cells"][:, 1].tolist()):
            pgas = sorted({float(data["pga_g"][p]) for p in data["cells"][data["cells"][:, 1] == r, 2]})
            metadata = dict(data["record_metadata"][r])
            metadata["fema_record_id"] = metadata.pop("record_id", None)
            rows.append({**metadata, "record_id": r, "name": data["record_ids"][r], "pga_g": pgas})
        return rows
