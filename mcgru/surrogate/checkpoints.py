"""Checkpoints of a trained surrogate: one format, Lightning's.

A run's Lightning checkpoint (``best-<epoch>.ckpt``, ``last.ckpt``) holds the module's
hyper-parameters (plain containers: the config and the `mcgru.simulate.Signature`, the names and
units of what the network takes and gives) and its state, scalers and training ranges included,
so `load` rebuilds a `SurrogateModule` that predicts in the responses' units from it alone. `export` derives the
run's small artifact ``checkpoint/best.pt`` from it: the same checkpoint without the optimiser and
loop states (loadable with ``torch.load(path, weights_only=True)`` and by `load`), plus the
run's test metrics.

A checkpoint may come from anyone (a run of another store, a file sent by mail), so reading one
runs none of its content: torch loads tensors and plain containers only (``weights_only=True``,
passed explicitly, which TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD does not override; Lightning's resume
reads through `AtomicCheckpointIO.load_checkpoint` too); the simulator its signature names is
imported later only if mcgru knows that name already (`trusted_simulators`); and the sizes its
hyper-parameters give are built on torch's meta device (no memory) and held to the shapes of
its weights before the network is built (`load_module`).
"""

from __future__ import annotations

import contextlib
import inspect
import io
from pathlib import Path

import torch
import yaml
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mcgru import simulate
from mcgru.evaluation.intervals import Calibration
from mcgru.platform.files import replace_synced
from mcgru.surrogate.module import OLD_CHECKPOINT, SurrogateModule
from mcgru.units import with_unit

EXPORTED_KEYS = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")
"""What `export` keeps of a Lightning checkpoint."""
CALIBRATION_KEY = "calibration"
"""An exported checkpoint's `mcgru.evaluation.intervals.Calibration`, as plain data."""
REQUIRED_KEYS = ("state_dict", "hyper_parameters")
"""What `load` needs."""


def _file_kind(path: Path) -> str:
    """What a file that `torch.load` cannot read looks like, for an error message."""
    with open(path, "rb") as raw:
        head = raw.read(4096)
    if not head:
        return "an empty file"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (torch's format) that is damaged or holds more than tensors and plain containers"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return "binary data, not a torch file"
    return "a text file" if b"\0" not in head else "binary data, not a torch file"


def _tensors_of(path: Path, map_location="cpu"):
    """What a torch file holds, tensors and plain containers only (``weights_only=True`` passed:
    TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD overrides only an unset one); ValueError in one line."""
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: {'is a directory' if path.is_dir() else 'no such file'}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many types, with messages of many lines
        raise ValueError(f"checkpoint {path} is {_file_kind(path)}: torch.load(weights_only=True) "
                         f"cannot read it ({type(err).__name__})") from None


def read(path: str | Path) -> dict:
    """A checkpoint's content, loaded with ``weights_only=True``; the simulator it names checked.

    Raises:
        ValueError: one line naming the file and what it is, when it is not a checkpoint of a
            `SurrogateModule` (missing, a directory, not a torch file or one holding more than
            tensors and plain containers, a torch file without the keys of `REQUIRED_KEYS`), or
            when it names a simulator that is not one of `trusted_simulators`.
    """
    path = Path(path)
    content = _tensors_of(path)
    if not isinstance(content, dict):
        raise ValueError(f"checkpoint {path} holds a {type(content).__name__}, not an mcgru checkpoint")
    missing = [key for key in REQUIRED_KEYS if key not in content]
    hyper = content.get("hyper_parameters")
    if missing or not isinstance(hyper, dict) or "model" not in hyper:
        raise ValueError(f"checkpoint {path} is a torch file but not an mcgru checkpoint "
                         f"(no {', '.join(missing) or 'hyper_parameters.model'})")
    if "signature" not in hyper:
        raise ValueError(f"checkpoint {path} {OLD_CHECKPOINT}")
    _check_simulator(path, hyper["signature"])
    return content


def trusted_simulators() -> tuple[str, ...]:
    """The simulators a checkpoint may name, so that loading it imports only code mcgru would
    import anyway: the built-in ones, those installed packages register under the entry points
    `mcgru.simulate.ENTRY_POINT_GROUP`, and those the installed cases name (`mcgru.data.cases`:
    the shipped case files and the user's), read from the case files without importing any."""
    from mcgru.data import cases

    named = []
    for case in cases.CASES:
        try:
            named.append(str((yaml.safe_load(cases.case_config_path(case).read_text()) or {})["simulator"]["name"]))
        except (OSError, yaml.YAMLError, KeyError, TypeError):  # a broken case names nothing
            continue
    return tuple(dict.fromkeys([*simulate.names(), *named]))


def _check_simulator(path: Path, signature) -> None:
    """ValueError (one line, nothing imported) unless ``signature`` names a trusted simulator."""
    name = signature.get("simulator") if isinstance(signature, dict) else None
    if not isinstance(name, str):
        raise ValueError(f"checkpoint {path}: its hyper-parameter 'signature' names no simulator")
    trusted = trusted_simulators()
    if name not in trusted:
        raise ValueError(f"checkpoint {path} names the simulator {name!r}, which mcgru does not know, and is refused "
                         f"(nothing imported): a checkpoint may name a built-in simulator, one registered under the "
                         f"entry points {simulate.ENTRY_POINT_GROUP} or one an installed case names: "
                         f"{', '.join(trusted)}")


def _arguments(hyper: dict) -> dict:
    """The hyper-parameters `SurrogateModule` takes (Lightning's loader drops the others too)."""
    taken = inspect.signature(SurrogateModule.__init__).parameters
    return {key: value for key, value in hyper.items() if key in taken and key != "self"}


def _described(model) -> str:
    sizes = ", ".join(f"{k} {v}" for k, v in model.items() if k != "name") if isinstance(model, dict) else model
    return f"model {model.get('name') if isinstance(model, dict) else '?'} ({sizes})"


def _check_sizes(path: Path, hyper: dict, weights: dict) -> None:
    """Refuse (one line) hyper-parameters that would build other tensors than ``weights`` holds,
    before any is allocated: every integer of the model section at most the largest size (or
    count) the weights hold, then the module built on the meta device, shape for shape."""
    if not all(isinstance(value, torch.Tensor) for value in weights.values()):
        raise ValueError(f"checkpoint {path}: its state_dict holds more than tensors")
    shapes = {key: tuple(value.shape) for key, value in weights.items()}
    largest = max([len(shapes), *(max(shape, default=1) for shape in shapes.values())])
    model = hyper["model"]
    for key, value in (model.items() if isinstance(model, dict) else ()):
        if isinstance(value, int) and not isinstance(value, bool) and value > largest:
            raise ValueError(f"checkpoint {path}: model.{key} = {value} is larger than any size its weights hold "
                             f"({largest}); refused before building the network")
    try:
        with torch.device("meta"):  # shapes without memory
            expected = {k: tuple(v.shape) for k, v in SurrogateModule(**_arguments(hyper)).state_dict().items()}
    except (RuntimeError, ValueError, TypeError, KeyError, AttributeError) as err:
        raise ValueError(f"checkpoint {path}: its hyper-parameters make no model ({type(err).__name__}: "
                         f"{(str(err).splitlines() or [''])[0]})") from None
    for key in [*expected, *(k for k in shapes if k not in expected)]:
        if expected.get(key) != shapes.get(key):
            made, held = (list(s) if s is not None else "nothing" for s in (expected.get(key), shapes.get(key)))
            raise ValueError(f"checkpoint {path}: its hyper-parameters ({_described(model)}) make {key} {made}, but "
                             f"its weights hold {held}; refused before building the network")


def load_module(path: str | Path) -> SurrogateModule:
    """The `SurrogateModule` of a checkpoint, in eval mode on the CPU, built from the one read of
    the file (`read`) once its sizes are held to its weights (`_check_sizes`).

    Raises:
        ValueError: as `read`, or one line naming the file when its hyper-parameters do not
            make its weights.
    """
    content = read(path)
    hyper, weights = content["hyper_parameters"], content["state_dict"]
    if not isinstance(weights, dict):
        raise ValueError(f"checkpoint {path}: its state_dict is a {type(weights).__name__}, not a mapping")
    _check_sizes(Path(path), hyper, weights)
    try:
        module = SurrogateModule(**_arguments(hyper))
        module.load_state_dict(weights)
    except (RuntimeError, ValueError, TypeError, KeyError) as err:
        raise ValueError(f"checkpoint {path}: its weights do not fit {_described(hyper['model'])} "
                         f"({(str(err).splitlines() or [''])[0]})") from None
    module.calibration = _calibration(Path(path), content.get(CALIBRATION_KEY))
    return module.eval()


def _calibration(path: Path, content) -> Calibration | None:
    """The `Calibration` an exported checkpoint holds (None: a Lightning checkpoint, or an older export)."""
    if content is None:
        return None
    try:
        return Calibration.from_dict(content)
    except (KeyError, TypeError) as err:
        raise ValueError(f"checkpoint {path}: its {CALIBRATION_KEY} is not a band's calibration ({err})") from None


def export(checkpoint: str | Path, out: str | Path, metrics: dict[str, float],
           calibration: Calibration | None = None) -> Path:
    """Write ``out`` (`save`): ``checkpoint`` without optimiser and loop states, with ``metrics``
    and the bands' ``calibration`` (plain data, `CALIBRATION_KEY`)."""
    content = read(checkpoint)
    extra = {CALIBRATION_KEY: calibration.to_dict()} if calibration is not None else {}
    return save({**{key: content[key] for key in EXPORTED_KEYS if key in content},
                 "metrics": {k: float(v) for k, v in metrics.items()}, **extra}, out)


def save(content: dict, path: str | Path) -> Path:
    """``torch.save`` to ``.<name>.tmp`` beside ``path``, then renamed over it: a write that fails
    (a full disk, a read-only folder) leaves no half-written file and keeps an earlier one; the
    file is synced before the rename and its folder after (`replace_synced`: a power loss leaves
    the earlier checkpoint or the new one, never an empty file).

    Raises:
        OSError: one line naming ``path`` and why it could not be written.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    buffer = io.BytesIO()  # torch's own file writer fails with a RuntimeError, not an OSError
    torch.save(content, buffer)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(temporary, "wb") as file:
            file.write(buffer.getbuffer())
        replace_synced(temporary, path)
    except OSError as err:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from None
    return path


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writes through `save` (Lightning's own goes through a temporary
    file elsewhere, then a copy that a full disk can cut short: a half ``last.ckpt``)."""

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        save(checkpoint, path)

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        """What Lightning reads back: the checkpoint it resumes from (``trainer.fit(ckpt_path=...)``:
        ``--resume``) and the weights a ``ddp_spawn`` fit hands its parent (``.temp.ckpt``, a bare
        state): tensors and plain containers only, whatever ``weights_only`` or
        TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD ask (`_tensors_of`), ValueError in one line."""
        return _tensors_of(Path(path), map_location if map_location is not None else "cpu")


RANGE_TOLERANCE = 1e-9
"""Relative slack of `outside_training`: a feature derived again (e.g. the column's stiffness
from an OpenSees model) may differ from the dataset's in its last bits."""


def outside_training(ranges: dict[str, list[float]], values: dict[str, float], units: dict[str, str]) -> list[str]:
    """Which of ``values`` ({name: value}) lie outside ``ranges`` ({name: [min, max]}, e.g. a part
    of `SurrogateModule.ranges`), one line each naming the quantity, its unit and the range."""
    problems = []
    for name, value in values.items():
        low, high = ranges[name]
        slack = RANGE_TOLERANCE * max(abs(low), abs(high))
        if not low - slack <= value <= high + slack:
            problems.append(f"{with_unit(f'{name} = {value:g}', units.get(name, ''))} outside the training "
                            f"range [{low:g}, {high:g}]")
    return problems
