"""What the commands write and where: the command line they record, JSON documents, and path options (defaults in
the repository, paths a user passes relative to the working directory)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from service.core.paths import REPO_ROOT

F = TypeVar("F", bound=Callable[..., Any])


def command_line() -> str:
    """The invoking command line as model cards, manifests and reports record it."""
    return " ".join(["grasp-service", *sys.argv[1:]])


def write_json(path: Path, doc: Any, *, indent: int = 2, sort_keys: bool = False, announce: bool = True) -> Path:
    """Write ``doc`` as indented JSON with a trailing newline, creating the folders; say so unless ``announce`` is
    off (the commands that never did keep their output)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=indent, sort_keys=sort_keys) + "\n")
    if announce:
        click.echo(f"wrote {path}")
    return path


def repo_relative(path: Path) -> str:
    """``path`` as shown in ``--help``: relative to the repository when inside it, else as it is."""
    path = Path(path)
    return path.relative_to(REPO_ROOT).as_posix() if path.is_relative_to(REPO_ROOT) else str(path)


class _RepoPathOption(click.Option):
    """A path option whose ``--help`` shows its default relative to the repository."""

    def get_help_extra(self, ctx: click.Context) -> dict:
        extra = super().get_help_extra(ctx)
        if "default" in extra:
            extra["default"] = repo_relative(self.default)
        return extra


def path_option(*param_decls: str, default: Path | None = None, path_type: type = Path, exists: bool = False,
                file_okay: bool = True, dir_okay: bool = True, **option_kw: Any) -> Callable[[F], F]:
    """A click option holding a file or folder path. Its default is a repository path (absolute, so a command finds
    the same file from any folder) shown relative to the repository; a path the user passes stays as typed, that is
    relative to the working directory. ``option_kw`` goes to :func:`click.option` (``help``, ``required``)."""
    kind = click.Path(exists=exists, file_okay=file_okay, dir_okay=dir_okay, path_type=path_type)
    if default is not None:
        option_kw.update(default=default, show_default=True)
    return click.option(*param_decls, cls=_RepoPathOption, type=kind, **option_kw)
