"""Writing files so that nothing already written is lost, and telling files apart.

Every output of the project appears under its name only when it is complete: `atomic_output`
yields a temporary path in the same folder and renames it at the end, or removes it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets

from kpcnlib.errors import KpcnError, OutputError

__all__ = ["atomic_output", "make_folder", "write_text_atomic", "read_json", "file_digest"]


def _create_temporary(directory: str, prefix: str, suffix: str) -> str:
    """Create a new empty file in `directory` and return its path. Unlike mkstemp (always 0600) its
    mode is 0666 less the umask, so a finished output is as readable as one open() writes."""
    for _ in range(100):
        path = os.path.join(directory, prefix + secrets.token_hex(6) + suffix)
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory}: no free temporary name")


@contextlib.contextmanager
def atomic_output(path: str, suffix: str = ".tmp"):
    """Yield a temporary path in `path`'s folder; on success rename it to `path`, else remove it.

    So `path` is always either the old file or the complete new one, whatever stops the writer
    (an exception, a full disk, a kill: a killed writer leaves only a dot-prefixed temporary).
    Failures to write become OutputError naming `path`.
    """
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        tmp = _create_temporary(directory, "." + os.path.basename(path) + ".", suffix)
    except OSError as e:
        raise OutputError(f"{path}: cannot write here ({e.strerror or e})") from e
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, (OSError, RuntimeError)) and not isinstance(e, OutputError):
            raise OutputError(f"{path}: cannot write ({e})") from e
        raise


def make_folder(path: str) -> str:
    """os.makedirs(path, exist_ok=True), failing with an OutputError that names the folder."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot make this folder ({e.strerror or e})") from e
    return path


def write_text_atomic(path: str, text: str) -> None:
    """Write `text` to `path` so that `path` is either the old file or the complete new one."""
    with atomic_output(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)


def read_json(path: str) -> dict:
    """The JSON object in `path` (what write_text_atomic wrote); KpcnError naming the file when it
    cannot be read, is not JSON (a file cut short, a merge conflict in a committed record) or is
    not an object."""
    try:
        with open(path) as f:
            value = json.load(f)
    except OSError as e:
        raise KpcnError(f"{path}: cannot be read ({e.strerror or e})") from e
    except ValueError as e:   # JSONDecodeError, and UnicodeDecodeError for bytes that are not text
        raise KpcnError(f"{path}: not JSON ({e})") from e
    if not isinstance(value, dict):
        raise KpcnError(f"{path}: not a JSON object")
    return value


def file_digest(path: str) -> str:
    """SHA-256 of a file, or of every file of a folder with its relative name (the weights, or the
    exported model, an output was made with)."""
    digest = hashlib.sha256()
    files = [path] if not os.path.isdir(path) else sorted(
        os.path.join(folder, name) for folder, _, names in os.walk(path) for name in names)
    for file in files:
        if file != path:
            digest.update(os.path.relpath(file, path).encode() + b"\0")
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()
