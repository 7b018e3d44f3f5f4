"""Reading a TOML file into one clear error line: the one reader for robot metadata, experiment
configs and reality profiles (robots/ is the lowest layer, so every package may import it)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def read_toml(path: str | Path, error: type[Exception], missing: str = "no such file") -> dict[str, Any]:
    """The table in the TOML file at ``path``.

    A missing file raises ``error(f"{path}: {missing}")``; a file that is not TOML raises
    ``error(f"{path}: not valid TOML (<parser message>)")``. ``path`` is printed as the caller gave
    it. Other failures to read (a folder, bytes that are not UTF-8) propagate unchanged.
    """
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
