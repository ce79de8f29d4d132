"""A newer glibc for a linux.uml built against one the host lacks: Debian's libc6 (trixie's, or newer), set
as the binary's interpreter and rpath with patchelf. Nothing of the host changes.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

from exhil_dev.uml.debian import download, extract, find_package
from exhil_dev.uml.host import UmlError, say, tool

LIBC_SUITES = ("trixie", "forky", "sid")  # where to take a new enough glibc from, in order


def glibc_tuple(v: str) -> tuple[int, ...]:
    m = re.match(r"(?:\d+:)?(\d+(?:\.\d+)*)", v)
    return tuple(int(x) for x in m.group(1).split(".")) if m else ()


def host_glibc() -> tuple[int, ...]:
    try:
        return glibc_tuple(os.confstr("CS_GNU_LIBC_VERSION").split()[-1])
    except (ValueError, OSError, AttributeError, IndexError):
        return ()  # musl or unknown: bring our own


def required_glibc(stanza: dict[str, str]) -> tuple[int, ...]:
    m = re.search(r"libc6 \(>= ([^)]+)\)", stanza.get("Depends", ""))
    return glibc_tuple(m.group(1)) if m else ()


def wire_glibc(binary: Path, stanza: dict[str, str], dest: Path, downloads: Path) -> None:
    """Make ``binary`` (the linux.uml of ``stanza``'s package) run on this host: where the host's glibc is
    older than the package needs, a new enough libc6 from Debian, set as its interpreter and rpath."""
    need = required_glibc(stanza)
    host = host_glibc()
    if need and host and host >= need:
        say(f"host glibc {'.'.join(map(str, host))} is new enough, no patching")
    else:
        libc = None
        for lsuite in LIBC_SUITES:
            s = find_package(lsuite, "libc6")
            if s and glibc_tuple(s["Version"]) >= need:
                libc = s
                say(f"host glibc {'.'.join(map(str, host)) or '?'} < "
                    f"{'.'.join(map(str, need))}: using libc6 {s['Version']} from Debian {lsuite}")
                break
        if libc is None:
            raise UmlError(f"no Debian libc6 >= {'.'.join(map(str, need))} found")
        patchelf = tool("patchelf", "patchelf", "to run a linux.uml built for a newer glibc",
                        "`pip install patchelf`")
        ldeb = download(libc, downloads)
        try:
            # linux.uml links libc.so.6 only (plus the dynamic loader)
            extract(ldeb, dest / "libc", lambda n: re.fullmatch(
                r"usr/lib/x86_64-linux-gnu/(libc\.so\.6|ld-linux-x86-64\.so\.2)", n) is not None)
        finally:
            ldeb.unlink(missing_ok=True)
        libdir = dest / "libc" / "usr" / "lib" / "x86_64-linux-gnu"
        for lib in ("libc.so.6", "ld-linux-x86-64.so.2"):
            if not (libdir / lib).is_file():
                raise UmlError(f"{ldeb.name}: no {lib} in usr/lib/x86_64-linux-gnu")
        subprocess.run([patchelf, "--set-interpreter", str(libdir / "ld-linux-x86-64.so.2"),
                        "--set-rpath", str(libdir), str(binary)], check=True)
