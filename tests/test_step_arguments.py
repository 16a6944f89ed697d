"""One source of defaults (docs/ARCHITECTURE.md): every option the workflow always passes to a
step is required by that step, so its value comes from the validated config and nowhere else. A default in
a step's argparse that the workflow always overrides is a second, silent default: whoever runs the
step by hand, a benchmark or a test gets it instead of the config's."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex

import pytest

from conftest import REPO, make_workdir, run_snakemake

COMMAND = re.compile(r"-m uravatar\.steps\.(\w+) (.*?)(?: 2> \S+)?$")
# Options of every step (uravatar.steps._common.base_parser): a manual run may leave them out.
SHARED = {"--threads"}
# Options a rule leaves out for some subjects, where the step's default then holds.
CONDITIONAL = {("synth_phone", "--heldout")}  # a subject without held-out environments


def _planned_options(tmp_path) -> dict[str, set[str]]:
    """Step name → the options every planned job of it passes (over the main job and a video
    subject); an option only some jobs pass (a reference environment that only a synthetic
    subject has) may keep its default."""
    clip = tmp_path / "clip.mp4"
    clip.touch()  # a dry run reads no input (touching a shared clip would make every workflow rerun it)
    subjects = (REPO / "config" / "subjects.tsv").read_text().rstrip(
        "\n"
    ) + f"\nclip\tvideo\t{clip}\t0\tsky_sun\t\n"
    work = make_workdir(tmp_path, subjects=subjects)
    targets = [f"results/subjects/clip/{stage}" for stage in ("10_export", "12_eval_real")]
    result = run_snakemake(work, "-n", "-p", "--forceall", "--cores", "2", "all", *targets)
    assert result.returncode == 0, result.stderr[-3000:] + result.stdout[-3000:]
    passed: dict[str, set[str]] = {}
    for line in (result.stdout + result.stderr).splitlines():
        match = COMMAND.search(line)
        if match:
            options = {token.split("=")[0] for token in shlex.split(match.group(2)) if token.startswith("--")}
            step = match.group(1)
            passed[step] = passed[step] & options if step in passed else options
    return passed


def _step_parser(step: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser a step's main builds, caught as it asks for --help."""
    module = importlib.import_module(f"uravatar.steps.{step}")
    made = []
    make = module.base_parser

    def catching(description):
        made.append(make(description))
        return made[-1]

    monkeypatch.setattr(module, "base_parser", catching)
    with pytest.raises(SystemExit):
        module.main(["--help"])
    return made[0]


def test_every_option_the_workflow_always_passes_is_required_by_the_step(tmp_path, monkeypatch, capsys):
    passed = _planned_options(tmp_path)
    assert {"ingest", "head_pose", "finetune", "eval_real", "prior_train", "evaluate"} <= set(passed)
    defaulted = []
    for step, options in sorted(passed.items()):
        for action in _step_parser(step, monkeypatch)._actions:
            name = max(action.option_strings, key=len, default="")
            flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
            optional_input = action.default is None  # absent: no such folder, or the preset's own value
            if (
                name in options - SHARED
                and not (action.required or flag or optional_input)
                and (step, name) not in CONDITIONAL
            ):
                defaulted.append(f"{step} {name} (default {action.default!r})")
    capsys.readouterr()
    assert not defaulted, "options with a second default: " + ", ".join(defaulted)
