"""The CLI dispatcher: unknown commands list the valid ones; bad input becomes a
one-line error naming the problem."""

import pytest

from reflective_jax import cli


def test_unknown_command_lists_valid(capsys):
  with pytest.raises(SystemExit, match="unknown command 'trian'; valid: demo, generate"):
    cli.main(["trian"])
  cli.main(["--help"])
  out = capsys.readouterr().out
  assert all(name in out for name in cli.COMMANDS)


def test_user_errors_become_one_line(tmp_path, monkeypatch):
  missing = str(tmp_path / "missing")
  with pytest.raises(SystemExit, match=r"reflective-jax compare: error: no evaluation results"):
    cli.main(["compare", missing])
  monkeypatch.setenv("REFLECTIVE_JAX_DEBUG", "1")
  with pytest.raises(FileNotFoundError):
    cli.main(["compare", missing])
