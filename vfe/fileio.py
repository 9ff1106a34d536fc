"""Atomic file writes: the one mechanism every dataset, checkpoint and result file goes through."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one ``os.replace``
    (readers never see a half-written file), with ordinary permissions (mkstemp makes 0600); on
    an exception the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, obj, indent: int = 2) -> Path:
    """Atomic JSON write of ``obj`` (a results file is either the old one or the whole new one)."""
    import json

    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def report_json(obj, out: str | os.PathLike | None = None, indent: int = 2) -> None:
    """An analysis script's result: printed as JSON, and written atomically to ``out`` when given."""
    import json
    import sys

    if out:
        write_json(out, obj, indent)
    sys.stdout.write(json.dumps(obj, indent=indent) + "\n")


def read_json_artifact(path: str | os.PathLike, fmt: str, what: str, writer: str) -> dict:
    """The JSON object of a small fitted artefact (a landmark verifier, a frontier value), checked to be
    of format ``fmt``; a :class:`vfe.config.ConfigError` naming the file, ``what`` it should be and the
    ``writer`` that makes one otherwise (unreadable, not JSON, another format)."""
    import json

    from vfe.config import ConfigError

    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot read the {what} {path}: {e}") from e
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise ConfigError(f"{path} is not a {what} (expected 'format': {fmt!r}; write one with {writer})")
    return d
