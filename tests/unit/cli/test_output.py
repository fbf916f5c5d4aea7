"""The CLI's shared output helpers: the recorded command line, JSON documents, and path options (defaults in the
repository, paths a user passes relative to the working directory)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from service.cli.output import command_line, path_option, repo_relative, write_json
from service.core.paths import CHECKPOINT_DIR, REPO_ROOT


@click.command()
@path_option("--out", default=CHECKPOINT_DIR / "example.json", dir_okay=False, help="Where to write.")
@path_option("--extra", dir_okay=False)
def write_example(out: Path, extra: Path | None) -> None:
    write_json(out, {"extra": None if extra is None else str(extra)})


def test_command_line_names_the_command_and_its_arguments(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/some/venv/bin/grasp-service", "train", "creach", "--epochs", "3"])
    assert command_line() == "grasp-service train creach --epochs 3"


def test_write_json_creates_folders_and_ends_with_a_newline(tmp_path, capsys):
    path = tmp_path / "a" / "b" / "doc.json"
    assert write_json(path, {"b": 1, "a": [1, 2]}, indent=1) == path
    assert path.read_text() == '{\n "b": 1,\n "a": [\n  1,\n  2\n ]\n}\n'
    assert capsys.readouterr().out == f"wrote {path}\n"


def test_write_json_sorts_keys_and_stays_quiet_on_request(tmp_path, capsys):
    path = tmp_path / "doc.json"
    write_json(path, {"b": 1, "a": 2}, sort_keys=True, announce=False)
    assert path.read_text() == '{\n  "a": 2,\n  "b": 1\n}\n'
    assert capsys.readouterr().out == ""


def test_repo_relative_shows_repository_paths_relative_and_others_as_they_are(tmp_path):
    assert repo_relative(CHECKPOINT_DIR / "cgrasp.pt") == "models/checkpoints/cgrasp.pt"
    assert repo_relative(tmp_path / "x.json") == str(tmp_path / "x.json")


def test_a_default_is_the_repository_path_shown_relative_to_the_repository():
    runner = CliRunner()
    res = runner.invoke(write_example, ["--help"])
    assert res.exit_code == 0, res.output
    assert "[default: models/checkpoints/example.json]" in res.output
    assert str(REPO_ROOT) not in res.output
    option = next(p for p in write_example.params if p.name == "out")
    assert option.default == CHECKPOINT_DIR / "example.json" and Path(option.default).is_absolute()


def test_a_default_is_the_same_file_from_any_working_directory(tmp_path, monkeypatch):
    seen = []

    @click.command()
    @path_option("--out", default=CHECKPOINT_DIR / "example.json")
    def show(out: Path) -> None:
        seen.append(out)

    monkeypatch.chdir(tmp_path)
    assert CliRunner().invoke(show, []).exit_code == 0
    assert seen == [CHECKPOINT_DIR / "example.json"]


def test_a_path_the_user_passes_is_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(write_example, ["--out", "sub/doc.json", "--extra", "x/y.txt"])
    assert res.exit_code == 0, res.output
    assert res.output == "wrote sub/doc.json\n"  # as typed
    assert json.loads((tmp_path / "sub" / "doc.json").read_text()) == {"extra": "x/y.txt"}


def test_a_path_option_without_default_gives_none_and_can_be_required():
    seen = []

    @click.command()
    @path_option("--extra")
    @path_option("--out", file_okay=False, required=True)
    def show(extra: Path | None, out: Path) -> None:
        seen.append((extra, out))

    assert CliRunner().invoke(show, ["--out", "d"]).exit_code == 0
    assert seen == [(None, Path("d"))]
    res = CliRunner().invoke(show, [])
    assert res.exit_code == 2 and "Missing option '--out'" in res.output


def test_path_type_str_keeps_an_empty_value_empty():
    seen = []

    @click.command()
    @path_option("--refinenet", default=CHECKPOINT_DIR / "refinenet.pt", path_type=str)
    def show(refinenet: str) -> None:
        seen.append(refinenet)

    CliRunner().invoke(show, [])
    CliRunner().invoke(show, ["--refinenet", ""])
    assert seen == [str(CHECKPOINT_DIR / "refinenet.pt"), ""]


@pytest.mark.parametrize("exists", [True, False])
def test_exists_is_checked_against_the_working_directory(tmp_path, monkeypatch, exists):
    @click.command()
    @path_option("--init", path_type=str, dir_okay=False, exists=True)
    def show(init: str | None) -> None:
        click.echo(init)

    monkeypatch.chdir(tmp_path)
    if exists:
        (tmp_path / "ckpt.pt").write_bytes(b"")
    res = CliRunner().invoke(show, ["--init", "ckpt.pt"])
    assert (res.exit_code == 0) == exists, res.output
