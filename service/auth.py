"""API keys with scopes: who may match and who may change the maps.

Two scopes:

- ``match``: ``POST /v1/match`` (and ``/match``), ``POST /v1/images``, ``POST /v1/localize``,
  ``GET /v1/info``, ``GET /v1/maps``, ``GET /v1/maps/{id}``;
- ``admin``: everything ``match`` may, and ``POST /v1/maps`` (upload), ``DELETE
  /v1/maps/{id}``, ``POST /v1/maps/{id}/rollback``.

``/livez``, ``/readyz``, ``/metrics`` and the page's files need no key.

The keys file (``A2PM_API_KEYS_FILE``) holds one key a line as ``SCOPE SHA256`` (the hex
sha256 of the key, never the key itself; ``#`` starts a comment, blank lines are skipped);
``a2pm keys new --scope S --file F`` makes a random key, appends its line and prints the key
once.  The file is read at start (a missing, unreadable or malformed file stops the
service, naming the file and the line) and again whenever it changes (its size or
modification time): a new key works at the next request, without a restart; a broken
rewrite is logged and the keys before it stay.  ``A2PM_API_KEY`` (one key, both scopes) is
kept for setups made before scopes.  A presented key is hashed and compared with every
stored hash in constant time (``hmac.compare_digest``, no early exit), and never logged.
No key: 401; a known key without the route's scope: 403.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import threading
from pathlib import Path

from a2pm.errors import ConfigError
from a2pm.text_files import word_lines

__all__ = ["SCOPES", "KeyRing", "hash_key", "parse_keys", "new_key_line"]

log = logging.getLogger(__name__)

#: each scope and the scopes it includes
SCOPES = {"match": {"match"}, "admin": {"admin", "match"}}
_HEX = re.compile(r"^[0-9a-f]{64}$")


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def check_key(key: str, where: str) -> str:
    """A key as given in A2PM_API_KEY: not empty, no whitespace."""
    if not key:
        raise ConfigError(f"{where}: the key is empty", field="api_key")
    if any(c.isspace() for c in key):
        raise ConfigError(f"{where}: the key holds whitespace (a copy-paste with a newline?)",
                          field="api_key")
    return key


def parse_keys(text: str, path: str) -> list[tuple[str, str]]:
    """The ``(scope, sha256)`` lines of a keys file; a bad line raises naming its number."""
    out = []
    for number, _, parts in word_lines(text):
        where = f"{path} line {number}"
        if len(parts) != 2:
            raise ConfigError(f"{where}: expected 'SCOPE SHA256' (two words), got "
                              f"{len(parts)} word(s)", field="api_keys_file")
        scope, digest = parts[0], parts[1].lower()
        if scope not in SCOPES:
            raise ConfigError(f"{where}: unknown scope {scope!r}; allowed: "
                              f"{', '.join(SCOPES)}", field="api_keys_file")
        if not _HEX.match(digest):
            raise ConfigError(f"{where}: the key's sha256 must be 64 hex digits (the file "
                              "holds hashes, never keys: a2pm keys new makes the line)",
                              field="api_keys_file")
        out.append((scope, digest))
    return out


def new_key_line(scope: str) -> tuple[str, str]:
    """A fresh random key and its keys-file line."""
    import secrets
    if scope not in SCOPES:
        raise ConfigError(f"unknown scope {scope!r}; allowed: {', '.join(SCOPES)}",
                          field="scope")
    key = secrets.token_urlsafe(32)
    return key, f"{scope} {hash_key(key)}"


class KeyRing:
    """The service's keys: ``None`` for both when auth is off."""

    def __init__(self, key: str | None = None, keys_file: str | os.PathLike | None = None):
        self.path = Path(keys_file) if keys_file else None
        self._legacy = ([("admin", hash_key(check_key(key, "A2PM_API_KEY")))]
                        if key is not None else [])
        self._lock = threading.Lock()
        self._stamp = None
        self._entries: list[tuple[str, bytes]] = []
        if self.path is not None:
            self._entries = self._read()  # at start a bad file stops the service

    @property
    def enabled(self) -> bool:
        return bool(self._legacy or self.path)

    def _read(self) -> list[tuple[str, bytes]]:
        try:
            st = self.path.stat()
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"A2PM_API_KEYS_FILE: cannot read {self.path}: {exc}",
                              field="api_keys_file") from None
        self._stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        return [(s, bytes.fromhex(d)) for s, d in parse_keys(text, str(self.path))]

    def _current(self) -> list[tuple[str, bytes]]:
        if self.path is not None:
            try:
                st = self.path.stat()
                stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
            except OSError:
                stamp = None
            if stamp != self._stamp:
                with self._lock:
                    try:
                        self._entries = self._read()
                        log.info("a2pm: keys file %s reloaded (%d keys)", self.path,
                                 len(self._entries))
                    except ConfigError as exc:  # keep serving with the keys before
                        self._stamp = stamp
                        log.error("a2pm: keys file not reloaded, the keys before stay: %s",
                                  exc.message)
        return self._entries + [(s, bytes.fromhex(d)) for s, d in self._legacy]

    def scopes_of(self, key: str | None) -> set[str] | None:
        """The scopes a presented key has (None: not a known key)."""
        if not key:
            return None
        digest = hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()
        found: set[str] = set()
        known = False
        for scope, stored in self._current():  # every entry compared: no early exit
            if hmac.compare_digest(digest, stored):
                known = True
                found |= SCOPES[scope]
        return found if known else None
