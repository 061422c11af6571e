"""One command-line style for every console script: plain help with an ``Examples:`` block, every option described,
booleans as ``--x/--no-x``, no help text naming a file of the repository that an installed toolkit does not have,
and option values checked before the heavy imports."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import typer

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def _commands():
    """(script and subcommand, click command) for every command of every console script."""
    out = []
    for name, target in sorted(SCRIPTS.items()):
        module, fn = target.split(":")
        mod = importlib.import_module(module)
        apps = [v for v in vars(mod).values() if isinstance(v, typer.Typer)]
        # the app whose runner is this script's function
        app = next(a for a in apps if _runs(getattr(mod, fn), a, mod))
        cmd = typer.main.get_command(app)
        if hasattr(cmd, "commands"):  # a group of subcommands
            out += [(f"{name} {sub}", c) for sub, c in sorted(cmd.commands.items())]
        else:
            out.append((name, cmd))
    return out


def _runs(fn, app, mod) -> bool:
    closure = [c.cell_contents for c in (getattr(fn, "__closure__", None) or ())]
    if closure:
        return app in closure
    return app is getattr(mod, "oracle_app", None) if fn.__name__ == "oracle_main" else \
        app is getattr(mod, "app", None)


COMMANDS = _commands()


def test_every_script_is_found():
    names = {n.split()[0] for n, _ in COMMANDS}
    assert names == set(SCRIPTS)


@pytest.mark.parametrize("name,cmd", COMMANDS, ids=[n for n, _ in COMMANDS])
def test_help_has_examples_and_describes_every_option(name, cmd):
    ctx = cmd.context_class(cmd, info_name=name)
    text = cmd.get_help(ctx)
    assert "Examples:" in text, f"{name}: no Examples: block"
    example = text.split("Examples:", 1)[1].split("Options:")[0]
    assert name in example, f"{name}: its examples do not show the command"
    for p in cmd.params:
        if p.param_type_name == "option" and p.name != "help":
            assert (p.help or "").strip(), f"{name} {p.opts[0]}: no help"
        if p.param_type_name == "option" and p.is_flag and p.name != "help" and not p.secondary_opts \
                and p.opts[0] != "--list":
            pytest.fail(f"{name} {p.opts[0]}: a boolean without its --no- form")
    assert "<bool>" not in text and "│" not in text
    # what a wheel does not ship: the repository's own folders
    assert not re.search(r"(?<![\w/])(fixtures|docs)/[\w./-]+", text), f"{name}: names a repository file"


def test_a_groups_list_of_commands_cuts_no_sentence():
    for name, target in sorted(SCRIPTS.items()):
        module, fn = target.split(":")
        for app in [v for v in vars(importlib.import_module(module)).values() if isinstance(v, typer.Typer)]:
            cmd = typer.main.get_command(app)
            if hasattr(cmd, "commands"):
                text = cmd.get_help(cmd.context_class(cmd, info_name=name))
                listed = text.split("Commands:", 1)[1]
                assert "..." not in listed, f"{name}: {listed}"


def test_data_takes_the_folder_or_its_dataset_yaml():
    for name, cmd in COMMANDS:
        for p in cmd.params:
            if p.param_type_name == "option" and "--data" in p.opts:
                assert "folder" in p.help and "dataset.yaml" in p.help, f"{name} --data: {p.help}"


@pytest.mark.parametrize("argv,words", [
    (["train-pose", "--img", "100", "--data", "x"], "multiple of 32"),
    (["eval-pose", "--weights", "x.pt", "--data", "x", "--split", "nope"], "--split"),
    (["predict-pose", "x", "--weights", "x.pt", "--engine", "nope"], "--engine"),
])
def test_bad_options_are_refused_before_torch_is_imported(argv, words, tmp_path):
    code = ("import sys, runpy\n"
            f"sys.argv = {argv!r}\n"
            "from importlib import import_module\n"
            f"mod, fn = {SCRIPTS[argv[0]]!r}.split(':')\n"
            "try:\n"
            "    getattr(import_module(mod), fn)()\n"
            "except SystemExit as e:\n"
            "    print('torch' in sys.modules, e.code)\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert words in r.stderr, r.stderr
    assert r.stdout.split() == ["False", "2"], (r.stdout, r.stderr, time.monotonic() - t0)
