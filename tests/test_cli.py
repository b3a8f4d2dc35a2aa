"""CLI conventions of every command in COMMANDS (docs/CLI.md): --help with an Example
line, -q/-v, --json where a command reports, exit codes 0/1/2, one-line errors."""
import json
import re
import sys

import click
import pytest
from cli_runner import run_main

from giga_tof_cl.cli import COMMANDS, LazyGroup, cli, main
from giga_tof_cl.errors import InputError

REPORTING_WITH_JSON = {"devices", "eval", "validate", "profile", "demo"}


run = run_main


def command(name):
    return LazyGroup().get_command(None, name)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_has_an_example_using_real_options(name):
    code, out, _ = run(name, "--help")
    assert code == 0
    m = re.search(rf"Example: (giga-tof {re.escape(name)}\b.*)", out)
    assert m, f"`giga-tof {name} --help` has no 'Example: giga-tof {name} ...' line"
    known = {opt for p in command(name).params for opt in getattr(p, "opts", [])}
    for token in m.group(1).split():
        if token.startswith("-"):
            assert token.split("=")[0] in known, f"example of {name} uses unknown {token}"


@pytest.mark.parametrize("name", ["denoise", "profile"])
def test_help_names_the_default_model(name):
    from giga_tof_cl.modelfile import DEFAULT_MODEL

    option = next(p for p in command(name).params if "--model" in getattr(p, "opts", []))
    assert f"(default: {DEFAULT_MODEL})" in option.help


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_unknown_option_is_a_usage_error(name):
    code, _, err = run(name, "--no-such-option")
    assert code == 2 and "No such option" in err


@pytest.mark.parametrize("name", sorted(REPORTING_WITH_JSON))
def test_reporting_commands_have_json(name):
    assert "--json" in {opt for p in command(name).params for opt in getattr(p, "opts", [])}


def test_group_options_and_usage_errors():
    code, out, _ = run("--help")
    assert code == 0 and "--quiet" in out and "--verbose" in out and "Example: giga-tof" in out
    for name in COMMANDS:
        assert name in out
    assert run("--version")[0] == 0
    assert run("no-such-command")[0] == 2
    assert run("demo", "--frames", "0")[0] == 2
    assert run("denoise")[0] == 2   # missing argument


@click.command("boom")
@click.option("--kind", type=click.Choice(["input", "multi", "bug", "interrupt", "os"]))
def boom(kind):
    """Fails on purpose (registered by the tests only).

    Example: giga-tof boom --kind input
    """
    if kind == "input":
        raise InputError("frame.exr: broken on purpose")
    if kind == "multi":
        raise InputError("first line\nsecond line\nthird line")
    if kind == "interrupt":
        raise KeyboardInterrupt
    if kind == "os":
        raise OSError(30, "Read-only file system", "out/x.exr")
    raise ZeroDivisionError("a bug")


@pytest.fixture
def with_boom(monkeypatch):
    monkeypatch.setitem(COMMANDS, "boom", f"{__name__}:boom")
    monkeypatch.setitem(sys.modules, __name__, sys.modules[__name__])


def test_errors_are_one_line_exit_1(with_boom):
    code, out, err = run("boom", "--kind", "input")
    assert (code, out, err) == (1, "", "error: frame.exr: broken on purpose\n")
    code, _, err = run("boom", "--kind", "multi")
    assert (code, err) == (1, "error: first line (2 more lines with --verbose)\n")
    code, _, err = run("boom", "--kind", "bug")
    assert code == 1 and len(err.splitlines()) == 1
    assert err.startswith("error: ZeroDivisionError: a bug") and "--verbose" in err
    code, _, err = run("boom", "--kind", "interrupt")
    assert (code, err.strip()) == (130, "error: interrupted")   # click ends the ^C line first


def test_what_the_file_system_refuses_is_one_line_naming_the_path(with_boom, tmp_path):
    """Commands that write folders (sample, synth, demo) printed Python's type and errno
    for a read-only file system or a file in the way."""
    code, _, err = run("boom", "--kind", "os")
    assert (code, err) == (1, "error: out/x.exr: read-only file system\n")
    (tmp_path / "afile").write_text("")
    code, _, err = run("sample", str(tmp_path / "afile" / "sub"))
    assert (code, err) == (1, f"error: {tmp_path / 'afile' / 'sub'}: not a directory\n")
    with pytest.raises(OSError):
        main(["-v", "boom", "--kind", "os"])


def test_verbose_gives_the_traceback(with_boom):
    with pytest.raises(InputError, match="broken on purpose"):
        main(["-v", "boom", "--kind", "input"])
    with pytest.raises(ZeroDivisionError):
        main(["--verbose", "boom", "--kind", "bug"])


def test_devices_json_is_machine_readable():
    code, out, _ = run("devices", "--json")
    assert code == 0
    rows = json.loads(out)
    assert rows and sum(r["default"] for r in rows) == 1
    assert {"index", "platform", "device", "global_mem_mb"} <= set(rows[0])


def test_quiet_silences_reports(tmp_path):
    code, out, err = run("-q", "synth", tmp_path / "seq", "--frames", "2", "--size", "16x16")
    assert code == 0 and out == "" and err == ""
    code, out, _ = run("synth", tmp_path / "seq2", "--frames", "2", "--size", "16x16")
    assert code == 0 and "wrote 2 frames" in out
    code, _, err = run("synth", tmp_path / "seq", "--frames", "2", "--size", "16x16")
    assert code == 1 and "not empty" in err and len(err.splitlines()) == 1


def test_cli_group_is_the_entry_point():
    assert cli.name and isinstance(cli, LazyGroup)


def test_torch_side_commands_without_torch_say_how_to_install(monkeypatch):
    import importlib.util

    from giga_tof_cl.cli import require_torch
    from giga_tof_cl.errors import GigaTofError

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "torch" else real(name, *a))
    with pytest.raises(GigaTofError, match=r"validate needs PyTorch: pip install 'giga-tof-cl\[train\]'"):
        require_torch("validate")


def test_missing_training_extra_is_one_line_naming_what_to_install(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("moderngl", "torch") else real(name, *a))
    code, out, err = run("demo", "--out", "never-written")
    assert (code, out) == (1, "")
    assert err == "error: demo needs moderngl: pip install 'giga-tof-cl[train]'\n"
    code, _, err = run("synth", "never-written", "--frames", "2")
    assert code == 1 and err == "error: synth needs moderngl: pip install 'giga-tof-cl[train]'\n"
    code, _, err = run("validate")
    assert code == 1 and err == "error: validate needs PyTorch: pip install 'giga-tof-cl[train]'\n"


def test_engine_commands_import_no_training_code():
    """The engine's own CLI modules (and the group, which lists the training package's
    commands by name) load nothing of giga_tof_train until such a command runs."""
    import subprocess

    engine_modules = [name for name, target in COMMANDS.items()
                      if target.startswith("giga_tof_cl.")]
    assert {"devices", "denoise", "profile"} <= set(engine_modules)
    imports = "; ".join(f"import {COMMANDS[n].split(':')[0]}" for n in engine_modules)
    code = (f"import sys; import giga_tof_cl.cli; {imports}; "
            "loaded = sorted(m for m in sys.modules if m.startswith('giga_tof_train')); "
            "assert not loaded, loaded")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert all(target.startswith(("giga_tof_cl.cli.", "giga_tof_train.cli."))
               for target in COMMANDS.values())
