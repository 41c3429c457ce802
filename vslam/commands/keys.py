"""`vslam keys add | list | remove`: the service's API keys (stored hashed, see server.keys)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail

FileOption = Annotated[
    Path | None,
    typer.Option(
        "--file",
        help="Keys file (default: VSLAM_API_KEYS_FILE, else api_keys.jsonl in the data folder).",
    ),
]
DataDirOption = Annotated[
    Path | None, typer.Option(help="The service's data folder (default: as `vslam serve`).")
]


def _keys_path(file: Path | None, data_dir: Path | None) -> Path:
    """The keys file `vslam serve` would read with the same environment and data folder."""
    if file is not None:
        return file.expanduser()
    from pydantic import ValidationError

    from server.settings import Settings

    try:
        settings = Settings(**({"data_dir": data_dir} if data_dir is not None else {}))
    except ValidationError as exc:
        raise fail(f"invalid settings: {exc}") from None
    return settings.keys_path


def register(app: typer.Typer) -> None:
    """Add the `keys` command group to the `vslam` CLI."""
    from server.keys import ApiKey, ApiKeyError, hash_key, new_key, read_file
    from server.keys import write_file as write_keys

    keys = typer.Typer(
        help="API keys of the service: one tenant per key name; stored as SHA-256 hashes.",
        no_args_is_help=True,
    )
    app.add_typer(keys, name="keys")

    def load(path: Path) -> list[ApiKey]:
        try:
            return read_file(path)
        except ApiKeyError as exc:
            raise fail(str(exc)) from None

    @keys.command("add")
    def add(
        name: Annotated[str, typer.Argument(help="Tenant name (letters, digits, . _ -).")],
        admin: Annotated[
            bool, typer.Option("--admin", help="The key sees every tenant's jobs and sessions.")
        ] = False,
        env: Annotated[
            bool,
            typer.Option(
                "--env", help="Write no file; print the VSLAM_API_KEYS entry of the key instead."
            ),
        ] = False,
        file: FileOption = None,
        data_dir: DataDirOption = None,
    ) -> None:
        """Make a new random key for tenant NAME, store its hash and print the key (only once).

        The key alone is printed on stdout (`KEY=$(vslam keys add alice)`); a running server
        picks the new key up from the file without a restart."""
        from server.keys import ADMIN_TENANT, reserved_name

        if name.lower() == ADMIN_TENANT:
            raise fail(reserved_name(name))
        key = new_key()
        try:
            entry = ApiKey(name, hash_key(key), "admin" if admin else "user")  # checks the name
        except ApiKeyError as exc:
            raise fail(str(exc)) from None
        if env:
            typer.echo(
                f"VSLAM_API_KEYS entry of the {entry.role} key of {name!r} (append it, "
                f"comma-separated): {entry.name}:{entry.sha256}:{entry.role}",
                err=True,
            )
        else:
            path = _keys_path(file, data_dir)
            try:
                write_keys(path, [*load(path), entry])
            except OSError as exc:
                raise fail(f"cannot write {path}: {exc}") from None
            typer.echo(f"added a key of {name!r} (role {entry.role}) to {path}", err=True)
        typer.echo("the key is shown only this once; only its SHA-256 is stored:", err=True)
        typer.echo(key)

    @keys.command("list")
    def list_(file: FileOption = None, data_dir: DataDirOption = None) -> None:
        """Print the stored keys: tenant, role and the start of each hash (never a key)."""
        path = _keys_path(file, data_dir)
        entries = load(path)
        if not entries:
            typer.echo(f"no keys in {path}", err=True)
        for entry in entries:
            typer.echo(f"{entry.name}\t{entry.role}\tsha256:{entry.sha256[:12]}")

    @keys.command("remove")
    def remove(
        name: Annotated[str, typer.Argument(help="Tenant whose keys are removed.")],
        sha256: Annotated[
            str | None,
            typer.Option(help="Remove only the key whose hash starts with this (see `list`)."),
        ] = None,
        file: FileOption = None,
        data_dir: DataDirOption = None,
    ) -> None:
        """Remove the keys of tenant NAME (or one of them); a running server stops accepting
        them at once. The tenant's jobs stay (admin keys still see them)."""
        path = _keys_path(file, data_dir)
        entries = load(path)
        prefix = (sha256 or "").removeprefix("sha256:").lower()
        gone = [e for e in entries if e.name == name and e.sha256.startswith(prefix)]
        if not gone:
            which = f" with a hash starting {prefix!r}" if prefix else ""
            raise fail(f"no key of {name!r}{which} in {path}")
        try:
            write_keys(path, [e for e in entries if e not in gone])
        except OSError as exc:
            raise fail(f"cannot write {path}: {exc}") from None
        typer.echo(f"removed {len(gone)} key(s) of {name!r} from {path}", err=True)
