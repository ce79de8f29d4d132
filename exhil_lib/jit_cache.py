"""numba's on-disk caches (``cache=True``), kept loadable across a move of the code.

numba's cache index pickles the signatures it compiled, and a signature names the Python classes of its
arguments by module (exhil_lib.machine.LinkageGeometry). After such a class moves, an index written
before cannot be unpickled, and numba raises ModuleNotFoundError at the first call instead of compiling
afresh: a checkout updated in place would stop with a traceback. Each module that caches compiled code
calls `forget_unloadable_caches(__file__)` at import (a few ms), which deletes the indexes this
interpreter cannot read, so that numba compiles again and writes a new one.
"""

from __future__ import annotations

import pickle
from pathlib import Path


def forget_unloadable_caches(source_file: str) -> list[Path]:
    """Delete the numba cache indexes of `source_file` that cannot be unpickled; returns them."""
    src = Path(source_file)
    dropped = []
    for index in (src.parent / "__pycache__").glob(f"{src.stem}.*.nbi"):
        try:
            with open(index, "rb") as f:
                pickle.load(f)                     # numba's version
                pickle.loads(f.read())             # (source stamp, overloads): names the argument classes
        except Exception:  # noqa: BLE001 - whatever stops numba from reading it, it is stale
            index.unlink(missing_ok=True)
            dropped.append(index)
    return dropped


def forget_stale_caches(source_file: str, *depends_on: str) -> list[Path]:
    """Delete the numba cache indexes of `source_file` older than a module its kernels call (`depends_on`:
    their files). numba keys a cache on its own module's file alone, and a kernel compiled with another
    module's kernels (or constants) inlined would go on running their old code after an edit of that
    module; without its index numba compiles afresh. A few stat() calls at import."""
    src = Path(source_file)
    newest = max(Path(d).stat().st_mtime for d in (*depends_on, source_file))
    dropped = []
    for index in (src.parent / "__pycache__").glob(f"{src.stem}.*.nbi"):
        try:
            if index.stat().st_mtime < newest:
                index.unlink()
                dropped.append(index)
        except OSError:
            pass
    return dropped
