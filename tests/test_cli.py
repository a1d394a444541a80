"""The ``cbp-prio`` entry point: every command registered, described, and importable on demand only."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cbp_prio.cli import COMMANDS, CommandModuleError, command_help, main

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_a_one_line_help_and_its_own_options(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = command_help(COMMANDS[name])
    assert summary and "\n" not in summary and not summary.startswith("(run")
    with pytest.raises(SystemExit) as exc:
        main([name, "-h"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: cbp-prio {name}")
    assert " ".join(summary.split()) in " ".join(out.split())


def test_command_help_reads_the_literal_without_importing() -> None:
    code = (
        "import sys\n"
        "from cbp_prio.cli import COMMANDS, command_help\n"
        "before = set(sys.modules)\n"
        "[command_help(m) for m in COMMANDS.values()]\n"
        "loaded = sorted(m for m in set(sys.modules) - before if m.startswith('cbp_prio'))\n"
        "heavy = sorted(m for m in ('torch', 'matplotlib', 'libsumo', 'casadi') if m in sys.modules)\n"
        "print(loaded, heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "[]"]


def test_top_level_help_lists_what_each_command_does() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cbp_prio.cli", "--help"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    for name, module in COMMANDS.items():
        assert f"{name} {' '.join(command_help(module).split())}" in text
    assert "(run `cbp-prio" not in text


def test_command_help_names_a_module_without_help(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "cbp_cli_nohelp.py").write_text('HELP = "a" + "b"\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(CommandModuleError, match=r"cbp_cli_nohelp\.py: no module-level HELP string literal"):
        command_help("cbp_cli_nohelp")
    with pytest.raises(CommandModuleError, match="command module not found"):
        command_help("cbp_cli_does_not_exist")
