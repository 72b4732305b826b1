"""Checkpoints of a trained surrogate: one format, Lightning's.

A run's Lightning checkpoint (``best-<epoch>.ckpt``, ``last.ckpt``) holds the module's
hyper-parameters (plain containers: the config and the `mcgru.simulate.Signature`, the names and
units of what the network takes and gives) and its state, scalers and training ranges included,
so `load` rebuilds a `SurrogateModule` that predicts in the responses' units from it alone. `export` derives the
run's small artifact ``checkpoint/best.pt`` from it: the same checkpoint without the optimiser and
loop states (loadable with ``torch.load(path, weights_only=True)`` and by `load`), plus the
run's test metrics.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mcgru.surrogate.module import OLD_CHECKPOINT, SurrogateModule
from mcgru.units import with_unit

EXPORTED_KEYS = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")
"""What `export` keeps of a Lightning checkpoint."""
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


def read(path: str | Path) -> dict:
    """A checkpoint's content, loaded with ``weights_only=True``.

    Raises:
        ValueError: one line naming the file and what it is, when it is not a checkpoint of a
            `SurrogateModule` (missing, a directory, not a torch file, a torch file without the
            keys of `REQUIRED_KEYS`).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: {'is a directory' if path.is_dir() else 'no such file'}")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types, with messages of many lines
        raise ValueError(f"checkpoint {path} is {_file_kind(path)}: torch.load(weights_only=True) "
                         f"cannot read it ({type(err).__name__})") from None
    if not isinstance(content, dict):
        raise ValueError(f"checkpoint {path} holds a {type(content).__name__}, not an mcgru checkpoint")
    missing = [key for key in REQUIRED_KEYS if key not in content]
    if missing or "model" not in content.get("hyper_parameters", {}):
        raise ValueError(f"checkpoint {path} is a torch file but not an mcgru checkpoint "
                         f"(no {', '.join(missing) or 'hyper_parameters.model'})")
    if "signature" not in content["hyper_parameters"]:
        raise ValueError(f"checkpoint {path} {OLD_CHECKPOINT}")
    return content


def load_module(path: str | Path) -> SurrogateModule:
    """The `SurrogateModule` of a checkpoint, in eval mode on the CPU (`ValueError` as `read`, or
    when its weights do not fit its model)."""
    content = read(path)
    try:
        module = SurrogateModule.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path}: its weights do not fit model "
                         f"{content['hyper_parameters']['model'].get('name')} ({str(err).splitlines()[0]})") from None
    return module.eval()


def export(checkpoint: str | Path, out: str | Path, metrics: dict[str, float]) -> Path:
    """Write ``out`` (`save`): ``checkpoint`` without optimiser and loop states, with ``metrics``."""
    content = read(checkpoint)
    return save({**{key: content[key] for key in EXPORTED_KEYS if key in content},
                 "metrics": {k: float(v) for k, v in metrics.items()}}, out)


def save(content: dict, path: str | Path) -> Path:
    """``torch.save`` to ``.<name>.tmp`` beside ``path``, then renamed over it: a write that fails
    (a full disk, a read-only folder) leaves no half-written file and keeps an earlier one.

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
        os.replace(temporary, path)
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
