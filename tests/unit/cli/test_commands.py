"""The ``grasp-service`` command tree: every group and command answers ``--help``, keeps its name, takes its path
defaults from the repository, and ``--help`` stays fast (no heavy imports)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from service.cli import main
from service.core.paths import REPO_ROOT

COMMANDS = {
    "serve", "worker", "openapi", "build-assets", "build-bps", "build-reach-envelope", "demo",
    "synth reaches", "synth grasps", "synth grasp-shards", "synth grasp-index", "synth objects",
    "train cgrasp", "train refinenet", "train cgrasp-preview", "train creach",
    "eval cgrasp", "eval fetch-real", "eval creach", "eval wholebody", "eval contact-ceiling",
    "bench grasp", "bench bodies", "bench reaching-field", "bench reaching-body", "bench load", "bench jobs",
    "bench cold", "bench api-start",
    "keys new",
}


def _walk(command: click.Command, path: tuple[str, ...] = ()):
    yield path, command
    if isinstance(command, click.Group):
        for name, sub in command.commands.items():
            yield from _walk(sub, (*path, name))


TREE = dict(_walk(main))


def test_the_command_tree_keeps_its_names():
    leaves = {" ".join(p) for p, c in TREE.items() if not isinstance(c, click.Group)}
    assert leaves == COMMANDS
    assert {" ".join(p) for p, c in TREE.items() if isinstance(c, click.Group) and p} == {"synth", "train", "eval",
                                                                                            "bench", "keys"}


@pytest.mark.parametrize("path", sorted(TREE), ids=lambda p: " ".join(p) or "grasp-service")
def test_every_command_answers_help(path):
    res = CliRunner().invoke(main, [*path, "--help"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("Usage:")


def test_every_path_default_is_a_repository_path_shown_relative_to_it():
    for path, command in TREE.items():
        for param in command.params:
            if isinstance(param.type, click.Path) and isinstance(param.default, (str, Path)):
                default = Path(param.default)
                assert default.is_absolute() and default.is_relative_to(REPO_ROOT), (path, param.name)
                res = CliRunner().invoke(main, [*path, "--help"])
                assert f"[default: {default.relative_to(REPO_ROOT).as_posix()}]" in " ".join(res.output.split()), \
                    (path, param.name)


def test_help_imports_no_heavy_dependencies():
    code = ("import sys; from service.cli import main; import json; "
            "print(json.dumps(sorted(m for m in ('torch', 'numpy', 'fastapi', 'pydantic_settings', 'trimesh') "
            "if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO_ROOT,
                         env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"}).stdout
    assert json.loads(out) == []


def test_openapi_writes_the_committed_document_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, ["openapi", "--out", "docs/openapi.json"])
    assert res.exit_code == 0, res.output
    assert res.output == "wrote docs/openapi.json\n"
    assert (tmp_path / "docs" / "openapi.json").read_text() == (REPO_ROOT / "openapi" / "openapi.json").read_text()


def test_keys_new_prints_a_fresh_key_and_the_line_that_admits_it():
    from service.api.auth import ApiKeys, parse_key_file

    outputs = [CliRunner().invoke(main, ["keys", "new", "game-backend"]) for _ in range(2)]
    assert all(r.exit_code == 0 for r in outputs), outputs[0].output
    keys = [r.output.split("key:", 1)[1].split()[0] for r in outputs]
    lines = [r.output.split("file line:", 1)[1].strip() for r in outputs]
    assert keys[0] != keys[1] and keys[0].startswith("gsk_")
    assert ApiKeys(parse_key_file(lines[0])).identify(keys[0]) == "game-backend"
    assert keys[0] not in lines[0]
    bad = CliRunner().invoke(main, ["keys", "new", "two words"])
    assert bad.exit_code == 2 and "key name" in bad.output
