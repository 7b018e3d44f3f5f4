"""Copying a URDF into another folder so that the copy loads and renders as the original did.

A URDF names its meshes and textures by ``package://`` URIs or by paths relative to its own folder,
and ``robots.urdf`` refuses a relative path that leaves the URDF's folder (or its ROS package): a
copy moved into robots/<name>/ or a policy folder could then fail to load, or lose its meshes. The
copy is the original text with only the file names that would resolve differently rewritten:

- a name that resolves to the same file from the copy (a ``package://`` URI found through
  ROS_PACKAGE_PATH or an installed package, as example-robot-data's) is kept byte for byte;
- otherwise, with ``mesh_dir``, the file is copied into it and named relative to the copy
  (init-robot: the robot folder is then self-contained, as a shipped robot's);
- otherwise (a policy folder's copy, which needs no meshes: they carry no physics here) the name is
  reduced to its file name, which is found nowhere beside the copy and is dropped at load, never
  refused.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from robots.urdf import RobotError, resolve_mesh_path

_FILE_ATTRIBUTE = re.compile(r'(<(?:mesh|texture)\b[^>]*?\bfilename=")([^"]*)(")')


def _resolves(filename: str, folder: Path) -> tuple[bool, Path | None]:
    """(whether the name is acceptable from ``folder``, the file it names there or None)."""
    try:
        return True, resolve_mesh_path(filename, folder)
    except RobotError:
        return False, None


def copy_urdf(source: Path, dest: Path, mesh_dir: Path | None = None) -> int:
    """Write ``source``'s text to ``dest`` with the file names rewritten as the module says; returns
    how many names were rewritten. A name the original itself refuses raises its RobotError."""
    source, dest = Path(source).resolve(), Path(dest)
    dest_dir = dest.parent.resolve()
    rewritten = 0
    taken: dict[str, Path] = {}

    def fix(match: re.Match) -> str:
        nonlocal rewritten
        name = match.group(2)
        original = resolve_mesh_path(name, source.parent)
        ok, there = _resolves(name, dest_dir)
        if ok and there == original:
            return match.group(0)
        rewritten += 1
        if mesh_dir is not None and original is not None:
            target = _unique(Path(mesh_dir) / original.name, original, taken)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(original, target)
            return f"{match.group(1)}{target.resolve().relative_to(dest_dir).as_posix()}{match.group(3)}"
        return f"{match.group(1)}{Path(name.removeprefix('file://')).name}{match.group(3)}"

    dest.write_text(_FILE_ATTRIBUTE.sub(fix, source.read_text()))
    return rewritten


def _unique(target: Path, original: Path, taken: dict[str, Path]) -> Path:
    """``target``, or target with a numeric suffix when another file already took that name."""
    stem, n = target, 1
    while str(target) in taken and taken[str(target)] != original:
        target = stem.with_name(f"{stem.stem}_{n}{stem.suffix}")
        n += 1
    taken[str(target)] = original
    return target
