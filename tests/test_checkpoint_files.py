"""A checkpoint from outside is data, never code: the simulator it names is imported only when mcgru
knows that name already (built in, an entry point, an installed case), the sizes its hyper-parameters
give are held to its weights before anything is allocated, a pickled object is refused even when
TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD asks torch to unpickle, and a written checkpoint is on the disk
(file, then folder, synced) before and after its rename. Crafted checkpoints of a tiny network, no
training: seconds."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import disk_events as disk
import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from mcgru.cli import main
from mcgru.data import cases
from mcgru.data.groundmotions import write_at2
from mcgru.surrogate import checkpoints
from mcgru.surrogate import module as module_room
from mcgru.surrogate.module import SurrogateModule

TINY = {"name": "gru", "hidden_size": 2, "num_layers": 1}


def tiny_content(model=None, simulator: str | None = None) -> dict:
    """A checkpoint's content: an untrained tiny network of the linear case (its signature, named
    ``simulator`` if given; ``model``: the hyper-parameters' model section, else `TINY`), weights of `TINY`."""
    module = SurrogateModule(TINY, signature=cases.signature("linear"), config={"case": "linear"})
    module.train_ranges.copy_(torch.tensor([[0.0, 1e9]] * 4 + [[0.0, 10.0]], dtype=torch.float64))
    hyper = dict(module.hparams)
    if model is not None:
        hyper["model"] = model
    if simulator is not None:
        hyper["signature"] = {**hyper["signature"], "simulator": simulator}
    return {"state_dict": module.state_dict(), "hyper_parameters": hyper, "pytorch-lightning_version": pl.__version__}


class MakesFolder:
    """Unpickled, it makes the folder ``path`` (what a pickled object can do: anything)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return os.makedirs, (self.path,)


def one_line(err: Exception | str) -> str:
    text = str(err)
    assert text and "\n" not in text.strip(), text
    return text


# --- 1. the simulator a checkpoint names -------------------------------------------------------


@pytest.fixture
def side_effect_module(tmp_path, monkeypatch):
    """A module ``mcgru_crafted`` on sys.path that writes ``imported.txt`` when imported."""
    marker = tmp_path / "imported.txt"
    (tmp_path / "mcgru_crafted.py").write_text(f"open({str(marker)!r}, 'w').write('imported')\nSIMULATOR = None\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield marker
    sys.modules.pop("mcgru_crafted", None)


def test_predict_from_a_checkpoint_naming_an_unknown_module_imports_nothing(side_effect_module, tmp_path, capsys):
    path = checkpoints.save(tiny_content(simulator="mcgru_crafted:SIMULATOR"), tmp_path / "crafted.pt")
    record = write_at2(tmp_path / "r.AT2", np.sin(np.arange(500) * 0.1), 0.01)
    code = main(["predict", str(path), "--record", str(record), "--pga", "0.3", "--mass", "1", "--stiffness", "100",
                 "--out", str(tmp_path / "out.csv")])
    err = capsys.readouterr().err
    assert not side_effect_module.exists() and "mcgru_crafted" not in sys.modules
    assert code == 2 and "mcgru_crafted:SIMULATOR" in one_line(err) and str(path) in err, err
    assert not (tmp_path / "out.csv").exists()


@pytest.mark.parametrize("name", ["os:path", "subprocess:Popen", "mcgru_crafted:SIMULATOR"])
def test_loading_a_checkpoint_refuses_a_simulator_mcgru_does_not_know(name, side_effect_module, tmp_path):
    path = checkpoints.save(tiny_content(simulator=name), tmp_path / "crafted.pt")
    with pytest.raises(ValueError) as refused:
        checkpoints.load_module(path)
    message = one_line(refused.value)
    assert name in message and "linear" in message and "entry point" in message, message
    assert not side_effect_module.exists()


def test_a_checkpoint_of_a_built_in_simulator_still_loads(tmp_path):
    path = checkpoints.save(tiny_content(), tmp_path / "fine.pt")
    module = checkpoints.load_module(path)
    assert module.signature.simulator == "linear" and not module.training


# --- 2. sizes held to the weights before anything is allocated ---------------------------------


@pytest.fixture
def built_sizes(monkeypatch):
    """The networks `SurrogateModule` asks for on a real device (not torch's meta device); one
    larger than 10_000 in any size is not built (RuntimeError, as a failed allocation)."""
    built = []
    real = module_room.build_model

    def recording(name, **kwargs):
        if torch.empty(0).device.type != "meta":
            built.append(kwargs)
            if max(v for v in kwargs.values() if isinstance(v, int)) > 10_000:
                raise RuntimeError("DefaultCPUAllocator: not enough memory (the test's stand-in)")
        return real(name, **kwargs)

    monkeypatch.setattr(module_room, "build_model", recording)
    return built


@pytest.mark.parametrize("model, named", [
    ({**TINY, "hidden_size": 100_000}, "hidden_size"),
    ({**TINY, "num_layers": 1_000_000}, "num_layers"),
    ({**TINY, "hidden_size": 3}, "network.rnn.weight_ih_l0"),  # in bounds, but not these weights
    ({**TINY, "name": "lstm"}, "network.rnn.weight_ih_l0"),
])
def test_sizes_that_the_weights_do_not_hold_are_refused_before_the_network_is_built(model, named, built_sizes,
                                                                                    tmp_path):
    path = checkpoints.save(tiny_content(model=model), tmp_path / "crafted.pt")
    built_sizes.clear()  # tiny_content's own
    with pytest.raises(ValueError) as refused:
        checkpoints.load_module(path)
    message = one_line(refused.value)
    assert str(path) in message and named in message, message
    assert built_sizes == [], "a network was built before its sizes were checked"


def test_a_checkpoint_whose_sizes_fit_builds_its_network_once(built_sizes, tmp_path):
    path = checkpoints.save(tiny_content(), tmp_path / "fine.pt")
    built_sizes.clear()  # tiny_content's own
    checkpoints.load_module(path)
    assert [sizes["hidden_size"] for sizes in built_sizes] == [2]


# --- 3. a pickled object, even with TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 ---------------------------


def test_a_pickled_object_is_refused_when_the_environment_asks_torch_to_unpickle(tmp_path, monkeypatch):
    made = tmp_path / "made-by-unpickling"
    path = tmp_path / "crafted.pt"
    torch.save({**tiny_content(), "loops": MakesFolder(made)}, path)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    for load in (checkpoints.load_module, checkpoints.read,
                 lambda p: checkpoints.AtomicCheckpointIO().load_checkpoint(p)):
        with pytest.raises(ValueError) as refused:
            load(path)
        assert str(path) in one_line(refused.value)
    assert not made.exists()


# --- 6. a checkpoint on the disk before and after its rename ------------------------------------


@pytest.fixture
def disk_events(monkeypatch):
    return disk.record(monkeypatch)


def test_last_ckpt_is_synced_before_its_rename_and_its_folder_after(disk_events, tmp_path):
    last = tmp_path / "run" / "last.ckpt"
    checkpoints.AtomicCheckpointIO().save_checkpoint(tiny_content(), last)
    assert disk.synced_in_order(disk_events, last), disk_events
    disk_events.clear()
    checkpoints.save(tiny_content(), last)  # over an earlier one
    assert disk.synced_in_order(disk_events, last), disk_events
