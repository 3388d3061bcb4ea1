"""All-or-nothing writing of a multi-file asset (a .gltf with its .bin and PNGs, a .usda ...).

Files are first written into a private staging folder beside the destination (same
file system), under their final names, so that tools choosing a format by the file
extension (OpenImageIO, USD) and relative references inside the asset work unchanged.
On success each file is moved into place with ``os.replace`` (atomic per file), the
main file last, so a reader never sees a main file whose resources are missing; on
any failure the staging folder is removed and nothing at the destination changes.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from ..errors import OutputError


class Staging:
    """A staging folder for the files of one asset whose main file is ``main``."""

    def __init__(self, main: Path):
        self.main = Path(main)
        self.dest = self.main.parent
        self.dir = Path(tempfile.mkdtemp(prefix=f".{self.main.name}.", suffix=".tmp", dir=self.dest))
        self.names: list[str] = []

    def path(self, name: str) -> Path:
        """Staging path of the file ``name`` (a bare file name, placed beside the main file)."""
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"not a bare file name: {name!r}")
        if name not in self.names:
            self.names.append(name)
        return self.dir / name

    def commit(self) -> None:
        """Move every staged file into place, the main file last."""
        order = [n for n in self.names if n != self.main.name] + [n for n in self.names if n == self.main.name]
        for n in order:
            src = self.dir / n
            if not src.is_file():
                raise OutputError(f"internal: staged file {n} was not written", self.main)
            os.replace(src, self.dest / n)


def check_suffix(main: str | os.PathLike, suffixes: tuple[str, ...]) -> Path:
    """``Path(main)``; raises :class:`OutputError` unless it ends in one of ``suffixes``."""
    main = Path(main)
    if main.suffix.lower() not in suffixes:
        raise OutputError(f"output must end in {' or '.join(suffixes)}", main)
    if main.is_dir():
        raise OutputError("output is a directory", main)
    return main


@contextmanager
def staged(main: str | os.PathLike, suffixes: tuple[str, ...]):
    """Context manager yielding a :class:`Staging` for the asset ``main``.

    ``main`` must end in one of ``suffixes`` (lower case); its folder is created if missing.
    Raises :class:`OutputError` when the location cannot be written.
    """
    main = check_suffix(main, suffixes)
    try:
        main.parent.mkdir(parents=True, exist_ok=True)
        st = Staging(main)
    except OSError as e:
        raise OutputError(f"cannot write here ({e.strerror or e})", main) from None
    try:
        yield st
        st.commit()
    except OSError as e:
        raise OutputError(f"cannot write ({e.strerror or e})", main) from None
    finally:
        shutil.rmtree(st.dir, ignore_errors=True)
