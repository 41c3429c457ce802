"""API keys: who may call the service, as which tenant, with which role.

Keys are stored hashed (SHA-256 of the key's UTF-8 text, hex); the clear key is shown once,
when it is made (`vslam keys add`), and never stored. Keys are random 256-bit strings, so a
plain SHA-256 is as strong as a slow password hash would be, and one request costs one hash.

Where keys come from (all of them are active at once):

- the keys file (`VSLAM_API_KEYS_FILE`, default `<data dir>/api_keys.jsonl`): JSON Lines, one
  `{"name": "alice", "sha256": "<64 hex>", "role": "user" | "admin"}` per line; blank lines
  and `#` comments are skipped. It is read again when its modification time changes, so keys
  added or removed by `vslam keys` apply without a restart;
- `VSLAM_API_KEYS`: entries `NAME:SHA256[:ROLE]` separated by commas or whitespace;
- `VSLAM_API_TOKEN` (the single shared token of earlier versions): an admin key of tenant
  `admin`.

`name` is the tenant: several keys may share one (key rotation); a `user` key sees only its
tenant's jobs and sessions, an `admin` key sees every tenant's.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import re
import secrets
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from server.settings import Settings

log = logging.getLogger(__name__)

Role = Literal["user", "admin"]
ROLES: tuple[Role, ...] = ("user", "admin")
#: The tenant of the legacy `VSLAM_API_TOKEN`, of every caller when authentication is off and
#: of the jobs recorded before jobs had owners.
ADMIN_TENANT = "admin"
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_HEX = re.compile(r"^[0-9a-f]{64}$")


class ApiKeyError(ValueError):
    """A keys file, a `VSLAM_API_KEYS` entry or a key name is malformed."""


@dataclass(frozen=True)
class ApiKey:
    """One stored key: its tenant `name`, the SHA-256 hex digest of the key and its role."""

    name: str
    sha256: str
    role: Role = "user"

    def __post_init__(self) -> None:
        check_name(self.name)
        if self.role == "user" and self.name.lower() == ADMIN_TENANT:
            raise ApiKeyError(reserved_name(self.name))
        if not isinstance(self.sha256, str) or not _HEX.match(self.sha256):
            raise ApiKeyError(f"key {self.name!r}: sha256 must be 64 lower-case hex digits")
        if self.role not in ROLES:
            raise ApiKeyError(f"key {self.name!r}: role must be one of {', '.join(ROLES)}")

    def line(self) -> str:
        """The key's line in a keys file."""
        return json.dumps({"name": self.name, "sha256": self.sha256, "role": self.role})


@dataclass(frozen=True)
class Principal:
    """Who is calling: the tenant `name` of the key presented, and whether it is an admin."""

    name: str
    admin: bool = False

    def owns(self, owner: str) -> bool:
        """True if this caller may see a resource of tenant `owner`."""
        return self.admin or owner == self.name

    @property
    def scope(self) -> str | None:
        """The tenant a listing is limited to (None: every tenant, for an admin)."""
        return None if self.admin else self.name


def reserved_name(name: str) -> str:
    """Why `name` cannot be a new tenant's."""
    return (
        f"the key name {name!r} is reserved: tenant {ADMIN_TENANT!r} owns the jobs of "
        "VSLAM_API_TOKEN and of stores from before API keys; choose another name"
    )


def check_name(name: str) -> str:
    """`name` if it is a valid tenant name (letters, digits, `.`, `_`, `-`; at most 64)."""
    if not isinstance(name, str) or not NAME.match(name):
        raise ApiKeyError(
            f"bad key name {name!r}: 1 to 64 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    return name


def hash_key(key: str) -> str:
    """SHA-256 hex digest of `key` (what is stored instead of the key)."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def new_key() -> str:
    """A fresh random key: 32 bytes from `secrets`, URL-safe base64 with a `vsk_` prefix."""
    return "vsk_" + secrets.token_urlsafe(32)


def parse_lines(text: str, source: str) -> list[ApiKey]:
    """The keys of a keys file's text (JSON Lines; `#` comments and blank lines skipped)."""
    keys = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ApiKeyError(f"{source}:{number}: not JSON ({exc.msg})") from None
        if not isinstance(entry, dict) or set(entry) - {"name", "sha256", "role"}:
            raise ApiKeyError(f"{source}:{number}: expected an object of name, sha256 and role")
        try:
            keys.append(ApiKey(entry.get("name"), entry.get("sha256"), entry.get("role", "user")))
        except ApiKeyError as exc:
            raise ApiKeyError(f"{source}:{number}: {exc}") from None
    return keys


def parse_env(text: str) -> list[ApiKey]:
    """The keys of a `VSLAM_API_KEYS` value: `NAME:SHA256[:ROLE]`, comma/space separated."""
    keys = []
    for entry in re.split(r"[\s,]+", text.strip()):
        if not entry:
            continue
        parts = entry.split(":")
        if len(parts) not in (2, 3):
            raise ApiKeyError(f"VSLAM_API_KEYS: {entry[:20]!r}... is not NAME:SHA256[:ROLE]")
        try:
            keys.append(ApiKey(*parts))  # type: ignore[arg-type]
        except ApiKeyError as exc:
            raise ApiKeyError(f"VSLAM_API_KEYS: {exc}") from None
    return keys


def read_file(path: Path) -> list[ApiKey]:
    """The keys in `path` (none when it does not exist)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as exc:
        raise ApiKeyError(f"cannot read the keys file {path}: {exc}") from None
    return parse_lines(text, str(path))


def write_file(path: Path, keys: list[ApiKey]) -> None:
    """Replace `path` by `keys` atomically (a temporary file renamed over it), mode 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("# vslam API keys (SHA-256 of each key); edit with `vslam keys`\n")
        f.writelines(k.line() + "\n" for k in keys)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Keyring:
    """Every active key; `authenticate` maps a presented key to its `Principal`.

    Thread-safe. The keys file is read again when its modification time (or size) changes;
    if it has become malformed the keys read before stay active and the error is logged.
    Authentication is off while no key has ever been configured; once one has, it stays on,
    so removing the last key locks everyone out instead of opening the service.
    """

    def __init__(self, path: Path | None, env_keys: list[ApiKey], token: str | None = None) -> None:
        self.path = path
        self._fixed = list(env_keys)
        if token:
            self._fixed.append(ApiKey(ADMIN_TENANT, hash_key(token), "admin"))
        self._lock = threading.Lock()
        self._stamp: tuple[int, int] | None = None
        self._from_file: list[ApiKey] = []
        self._secured = False
        self._reload(strict=True)

    def _file_stamp(self) -> tuple[int, int] | None:
        if self.path is None:
            return None
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        return (st.st_mtime_ns, st.st_size)

    def _reload(self, strict: bool) -> None:
        stamp = self._file_stamp()
        if stamp == self._stamp and self._stamp is not None:
            return
        try:
            keys = read_file(self.path) if stamp is not None and self.path else []
        except ApiKeyError as exc:
            if strict:
                raise
            log.error("keeping the previous API keys: %s", exc)
            self._stamp = stamp
            return
        if self._stamp is not None or keys:
            log.info("API keys: %d from %s", len(keys), self.path)
        self._stamp, self._from_file = stamp, keys

    @property
    def keys(self) -> list[ApiKey]:
        """The active keys (the file's as last read, then the environment's)."""
        with self._lock:
            self._reload(strict=False)
            keys = [*self._from_file, *self._fixed]
            self._secured = self._secured or bool(keys)
            return keys

    @property
    def enabled(self) -> bool:
        """True when authentication is on (a key is, or once was, configured)."""
        return bool(self.keys) or self._secured

    def authenticate(self, presented: str | None) -> Principal | None:
        """The principal of `presented`; None if it matches no key. With no key configured
        (ever), authentication is off and every caller is the admin tenant.

        The presented key's hash is compared with every stored hash in constant time (no
        early exit), so neither the timing nor the order reveals which key matched."""
        keys = self.keys  # reads the file once, and updates _secured
        if not self._secured:
            return Principal(ADMIN_TENANT, admin=True)
        if not presented:
            return None
        digest = hash_key(presented).encode()
        found: ApiKey | None = None
        for key in keys:
            if hmac.compare_digest(digest, key.sha256.encode()) and found is None:
                found = key
        if found is None:
            return None
        return Principal(found.name, admin=found.role == "admin")


def load_keyring(settings: Settings) -> Keyring:
    """The keyring `settings` describe (file, `VSLAM_API_KEYS`, `VSLAM_API_TOKEN`).

    Raises:
        ApiKeyError: a malformed file or entry, or a `VSLAM_API_KEYS_FILE` that does not exist.
    """
    if settings.api_keys_file is not None and not settings.api_keys_file.is_file():
        raise ApiKeyError(f"VSLAM_API_KEYS_FILE {settings.api_keys_file} is not a file")
    env = settings.api_keys.get_secret_value() if settings.api_keys else ""
    return Keyring(settings.keys_path, parse_env(env), settings.token)
