"""The API key that guards every /v1 route.

``FTC_API_KEY`` sets the key. Without it the service generates a random key on its first start, stores it
in ``<data_dir>/api_key`` readable only by its owner (mode 0600) and logs the file's path -- never the key
-- so an operator can read it; later starts reuse that file. No key is ever baked into code or images.
Keys are compared in constant time.
"""

from __future__ import annotations

import hmac
import logging
import os
import secrets
from pathlib import Path

from service.settings import Settings
from simulator.protocol import API_KEY_HEADER  # noqa: F401 - the header name, re-exported

logger = logging.getLogger(__name__)

#: Name of the generated key's file inside the data directory.
KEY_FILE_NAME = "api_key"


class ApiKeyFileError(RuntimeError):
    """The stored key file exists but cannot be used (empty, or readable by others)."""


def key_file_path(settings: Settings) -> Path:
    """Where a generated key lives: ``<data_dir>/api_key``."""
    return Path(settings.data_dir) / KEY_FILE_NAME


def resolve_api_key(settings: Settings) -> str:
    """The key in force: ``settings.api_key``, else the stored key, else a new one written with mode 0600.

    :param settings: the service settings (``api_key``, ``data_dir``).
    :return: the key requests must present in ``X-API-Key``.
    :raises ApiKeyFileError: when the stored key file is empty or has group/other permissions.
    """
    if settings.api_key:
        return settings.api_key
    path = key_file_path(settings)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_key_file(path)
    key = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w", encoding="ascii") as handle:
        handle.write(key + "\n")
    logger.warning("no FTC_API_KEY set: generated an API key, stored in %s (mode 0600)", path.resolve())
    return key


def _read_key_file(path: Path) -> str:
    mode = path.stat().st_mode & 0o777
    if mode & 0o077:
        raise ApiKeyFileError(f"{path} is readable by others (mode {mode:o}); run `chmod 600 {path}`")
    key = path.read_text(encoding="ascii").strip()
    if not key:
        raise ApiKeyFileError(f"{path} is empty; delete it to generate a new key, or set FTC_API_KEY")
    logger.info("using the API key stored in %s", path.resolve())
    return key


def key_matches(expected: str, presented: str | None) -> bool:
    """Whether ``presented`` is the key, compared in constant time."""
    if presented is None:
        return False
    return hmac.compare_digest(expected.encode("utf-8"), presented.encode("utf-8"))
