"""One flat exception tree for leafpipe.

Every error a user can cause by bad input is an :class:`InputError`: the CLI prints its one-line
message and exits with status 2, without a traceback and without writing output. Everything else
that goes wrong at run time is a :class:`LeafpipeError` (exit status 1, reason on the last line).
:func:`located_error` and :func:`first_line` make the one line of a file named by the shot.
"""

from __future__ import annotations


class LeafpipeError(Exception):
    """Base of all leafpipe errors; a run-time failure (exit status 1)."""

    exit_code = 1


class InputError(LeafpipeError):
    """Bad input from the user: a located one-line message, exit status 2."""

    exit_code = 2


class ConfigError(InputError):
    """A shot-config value that is missing, unknown, of the wrong type or out of range.

    Formats as ``FILE:LINE: key.path: message (got VALUE, expected ...)``.
    """

    def __init__(self, message: str, *, file: str | None = None, line: int | None = None,
                 key: str | None = None, got: object = None, expected: str | None = None,
                 has_got: bool = False):
        self.file, self.line, self.key = file, line, key
        self.got, self.expected, self.message = got, expected, message
        self.has_got = has_got or got is not None
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file or "<shot>"
        if self.line is not None:
            where += f":{self.line}"
        text = f"{where}: "
        if self.key:
            text += f"{self.key}: "
        text += self.message
        extra = []
        if self.has_got:
            extra.append(f"got {self.got!r}")
        if self.expected:
            extra.append(f"expected {self.expected}")
        if extra:
            text += f" ({', '.join(extra)})"
        return text


class DatasetError(InputError):
    """A motion-dataset file that is missing, corrupt or of an unsupported format version."""


class BackendError(InputError):
    """The requested Dr.Jit / Mitsuba backend cannot run here (message says how to fix it)."""


class AssetError(InputError):
    """A file named by the shot (mesh, texture, HDR) is missing or unreadable."""


def first_line(e: Exception) -> str:
    """The gist of a library's exception in one line: the last line of its message (where readers
    put the reason), else its type's name."""
    text = str(e).strip().splitlines()
    return text[-1].strip() if text else type(e).__name__


def located_error(loaded, key_path: tuple, message: str) -> AssetError:
    """An :class:`AssetError` at the shot's key ``key_path`` (e.g. ``("set", 0, "file")``):
    ``FILE:LINE: set[0].file: message``, the line where the key stands in the shot's YAML.

    Args:
        loaded: the :class:`leafpipe.config.LoadedShot` (its ``path`` and ``line_of``).
        key_path: the key's path, names and list indices.
        message: what is wrong with the file the key names.
    """
    file = str(loaded.path) if loaded.path else "<shot>"
    line = loaded.line_of(*key_path)
    where = f"{file}:{line}" if line is not None else file
    key = ""
    for p in key_path:
        key += f"[{p}]" if isinstance(p, int) else (f".{p}" if key else str(p))
    return AssetError(f"{where}: {key}: {message}")
