"""The command line's own behaviour: what `mcgru --help` and each command's parser import and
show, tune's choices, and the Trainer options that `trainer.<key>` passes on."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mcgru.cli import COMMANDS, main
from mcgru.config import TrainerConfig
from mcgru.data.cases import CASES, PRESETS
from mcgru.models import MODEL_NAMES

README = Path(__file__).resolve().parents[1] / "README.md"
HEAVY = ("torch", "lightning", "numpy", "scipy", "mlflow", "optuna", "pandas", "h5py")


def test_top_level_help_lists_every_command_and_imports_no_command():
    """`python -m mcgru --help` as a user runs it; -X importtime lists every module it imported."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "mcgru", "--help"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    imported = {line.rsplit("|", 1)[1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}
    assert "mcgru.cli" in imported  # the listing is read
    assert not {name for name in imported if name.partition(".")[0] in HEAVY}
    assert not {name for name in imported if name.startswith("mcgru.cli.")}
    listing = " ".join(done.stdout.split())
    for name, (_, line) in COMMANDS.items():
        assert f"{name} {line}" in listing


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_shows_its_own_arguments(command, capsys):
    with pytest.raises(SystemExit) as exit:
        main([command, "--help"])
    assert exit.value.code == 0
    shown = capsys.readouterr().out
    assert shown.startswith(f"usage: mcgru {command} ")
    flags = {"train": ["--max-epochs", "--tuned", "--print-config"], "tune": ["--storage", "--rungs"],
             "predict": ["--height", "--axial-ratio", "--mass", "--stiffness", "--input"],
             "simulate": ["--height", "--axial-ratio", "--mass", "--stiffness", "--input"],
             "compare": ["--runs", "--models"], "data": ["--scheduler"],
             "server": ["--host", "--password-file", "--open"]}.get(command, [])
    assert all(flag in shown for flag in flags), [flag for flag in flags if flag not in shown]


def test_the_training_commands_parsers_import_no_torch():
    """train / compare / tune / evaluate parse their arguments (and so refuse bad ones) without
    torch, Lightning or MLflow: those load when the command runs."""
    code = ("import json, sys\nfrom mcgru.cli import build_parser\n"
            "for command in ('train', 'compare', 'tune', 'evaluate'):\n    build_parser(command)\n"
            "print(json.dumps(sorted(m for m in sys.modules "
            "if m.partition('.')[0] in ('torch', 'lightning', 'mlflow'))))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout) == []


@pytest.mark.parametrize("given, wrong, choices", [
    (["tower", "--model", "mcgru"], "'tower'", CASES),
    (["linear", "--model", "gruu"], "'gruu'", MODEL_NAMES),
    (["linear", "--model", "mcgru", "--preset", "smok"], "'smok'", PRESETS),
])
def test_tune_refuses_an_unknown_case_model_or_preset_naming_the_valid_ones(given, wrong, choices, tmp_path,
                                                                             capsys):
    storage = tmp_path / "optuna.db"
    with pytest.raises(SystemExit) as exit:
        main(["tune", *given, "--rungs", "1", "--storage", f"sqlite:///{storage}"])
    assert exit.value.code == 2
    error = capsys.readouterr().err.splitlines()[-1]
    assert f"invalid choice: {wrong}" in error and all(choice in error for choice in choices), error
    assert not storage.exists()


@pytest.mark.parametrize("key, why", [
    ("accumulate_grad_batches", "accumulate_grad_batches is a Lightning Trainer option that mcgru does not pass on"),
    ("max_epoch", "max_epoch is no option of mcgru's trainer section nor of Lightning's Trainer"),
])
def test_a_trainer_key_that_is_not_passed_on_is_refused_naming_the_valid_keys(key, why, tmp_path, capsys):
    root, data = tmp_path / "store", tmp_path / "data"
    code = main(["train", "linear", "--preset", "smoke", "--set", f"trainer.{key}=2",
                 "--set", f"tracking.tracking_uri=sqlite:///{root}/mlflow.db", "--set", f"data.data_dir={data}"])
    assert code == 2
    error = capsys.readouterr().err
    assert why in error
    assert f"valid keys under trainer: {', '.join(sorted(TrainerConfig.model_fields))}" in error
    assert not data.exists() and not root.exists()  # refused before any data or run


def test_the_readme_names_exactly_the_trainer_options_that_pass_on():
    """The README's list is `TrainerConfig`'s Trainer options, and each is a keyword of
    Lightning's Trainer (so `trainer_kwargs` builds one)."""
    from lightning.pytorch import Trainer

    listed = re.search(r"holds these Lightning Trainer options, passed to it as they are:(.*?); and `patience`",
                       " ".join(README.read_text().split()))
    assert listed, "README: the list of trainer options is gone"
    passed = set(TrainerConfig().trainer_kwargs())
    assert set(re.findall(r"`(\w+)`", listed.group(1))) == passed
    assert passed <= set(inspect.signature(Trainer.__init__).parameters)
    assert set(TrainerConfig.model_fields) - passed == set(TrainerConfig.NOT_TRAINER_OPTIONS) == {"patience"}


def test_make_bench_times_the_start_up_of_the_help():
    """`bench.startup_seconds` runs the commands for real (a failing one raises)."""
    from mcgru import bench

    seconds = bench.startup_seconds(repeats=1)
    assert set(seconds) == {"mcgru --help", "mcgru train --help"} and all(s > 0 for s in seconds.values())
