"""``grasp-service keys new NAME``: a fresh API key and the ``GRASP_API_KEYS_FILE`` line that admits it."""

from __future__ import annotations

import click


@click.group()
def keys() -> None:
    """API keys (docs/operations.md, API keys)."""


@keys.command("new")
@click.argument("name")
def new(name: str) -> None:
    """Print a fresh key for NAME (give it to the client) and its key-file line (append it to GRASP_API_KEYS_FILE).

    The service stores only the line: the key's sha256, never the key."""
    from service.api.auth import KeyFileError, file_line, new_key

    key = new_key()
    try:
        line = file_line(name, key)
    except KeyFileError as exc:
        raise click.BadParameter(str(exc), param_hint="NAME") from exc
    click.echo(f"key:       {key}")
    click.echo(f"file line: {line}")
