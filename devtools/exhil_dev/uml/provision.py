"""Finding or provisioning a UML kernel that boots here and brings vcan0 up (``--setup``, automatic on the
first run): the one cached by a past setup, else the system's if a probe boot works, else Debian's
user-mode-linux package (sid, then forky: only the binary, the module indexes and the CAN modules), with a
newer glibc wired in where the host's is too old.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import tarfile
from pathlib import Path
from typing import Iterator

from exhil_dev.uml.boot import probe
from exhil_dev.uml.debian import download, extract, find_package
from exhil_dev.uml.glibc import wire_glibc
from exhil_dev.uml.host import UmlError, cache_dir, check_platform, guest_tools, say
from exhil_dev.uml.kernel import Kernel, cached_kernel, release_of, save_kernel, system_kernel

#: suites to take user-mode-linux from, in order: ones new enough for AMX hosts (6.1 and 6.12 fail)
UML_SUITES = tuple(os.environ.get("EXHIL_UML_SUITES", "sid forky").split())
#: modules kept from Debian's package (plus what they depend on); the rest (~170 MB) is not extracted
KEEP_MODULES = re.compile(
    r"^kernel/(net/can/|drivers/net/can/|drivers/net/(dummy|veth|tun)\.ko$)"
)


@contextlib.contextmanager
def _setup_lock() -> Iterator[None]:
    import fcntl

    cache_dir().mkdir(parents=True, exist_ok=True)
    with open(cache_dir() / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _modules_keep(modules_dep: str) -> set[str]:
    deps: dict[str, list[str]] = {}
    for line in modules_dep.splitlines():
        mod, _, rest = line.partition(":")
        deps[mod.strip()] = rest.split()
    want = {m for m in deps if KEEP_MODULES.match(m)}
    todo = list(want)
    while todo:
        for d in deps.get(todo.pop(), []):
            if d not in want:
                want.add(d)
                todo.append(d)
    return want


def provision_debian(suite: str, tried: set[str]) -> Kernel:
    stanza = find_package(suite, "user-mode-linux")
    if not stanza:
        raise UmlError(f"no user-mode-linux in Debian {suite}")
    version = stanza["Version"]
    if version in tried:
        raise UmlError(f"Debian {suite} has the same user-mode-linux {version} as already tried")
    tried.add(version)
    safe = re.sub(r"[^A-Za-z0-9.+-]", "_", version)
    dest = cache_dir() / f"uml-{safe}"
    downloads = cache_dir() / "downloads"
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    downloads.mkdir(exist_ok=True)
    say(f"Debian {suite}: user-mode-linux {version}")
    deb = download(stanza, downloads)
    try:
        # the binary, the modules.* indexes and the CAN modules; then whatever they depend on
        mod_re = re.compile(r"usr/lib/uml/modules/[^/]+/(modules\.[a-z.]+|(kernel/.*))")

        def wanted(n: str) -> bool:
            m = mod_re.fullmatch(n)
            return n == "usr/bin/linux.uml" or bool(
                m and (m.group(2) is None or KEEP_MODULES.match(m.group(2))))

        extract(deb, dest / "kernel", wanted)
        mods = dest / "kernel" / "usr" / "lib" / "uml" / "modules"
        releases = [p.name for p in mods.iterdir()] if mods.is_dir() else []
        if len(releases) != 1 or not (dest / "kernel" / "usr" / "bin" / "linux.uml").exists():
            raise UmlError(f"{deb.name}: expected usr/bin/linux.uml and one modules dir, "
                           f"found {releases}")
        rel = releases[0]
        keep = _modules_keep((mods / rel / "modules.dep").read_text())
        missing = {m for m in keep if not (mods / rel / m).exists()}
        if missing:  # dependencies outside KEEP_MODULES: a second pass
            prefix = f"usr/lib/uml/modules/{rel}/"
            extract(deb, dest / "kernel",
                    lambda n: n.startswith(prefix) and n[len(prefix):] in missing)
        missing = [m for m in keep if not (mods / rel / m).exists()]
        if missing:
            raise UmlError(f"{deb.name}: modules missing after extraction: {missing[:5]}")
    finally:
        deb.unlink(missing_ok=True)
    binary = dest / "linux"
    shutil.copy2(dest / "kernel" / "usr" / "bin" / "linux.uml", binary)
    (dest / "kernel" / "usr" / "bin" / "linux.uml").unlink()
    wire_glibc(binary, stanza, dest, downloads)
    rel = release_of(str(binary))
    modroot = dest / "modroot"
    (modroot / "lib").mkdir(parents=True)
    (modroot / "lib" / "modules").symlink_to(mods)
    return Kernel(str(binary), str(modroot), rel, f"Debian {suite} user-mode-linux {version}")


def setup(force: bool = False, *, allow_download: bool = True) -> Kernel:
    """Find (or provision) a UML kernel that boots here and brings vcan0 up. Cached."""
    check_platform()
    if not force and (k := cached_kernel()) is not None:
        return k  # no lock: the cache may be read-only (pre-seeded)
    with _setup_lock():
        if not force and (k := cached_kernel()) is not None:
            return k  # another process set it up while we waited
        guest_tools()  # fail early with a clear message (and install them when root)
        reasons = []
        k = system_kernel()
        if k is not None:
            say(f"probing {k.describe()}")
            ok, why = probe(k, quiet=True)
            if ok:
                say(f"ok: {why}")
                save_kernel(k)
                return k
            say(f"system linux.uml does not work here: {why}")
            reasons.append(f"system linux.uml: {why}")
        if not allow_download:
            raise UmlError("no working UML kernel; run `python -m exhil_dev.uml --setup`")
        tried: set[str] = set()
        for suite in UML_SUITES:
            try:
                k = provision_debian(suite, tried)
            except (UmlError, OSError, subprocess.CalledProcessError, tarfile.TarError) as e:
                say(f"Debian {suite}: {e}")
                reasons.append(f"Debian {suite}: {e}")
                continue
            say(f"probing {k.describe()}")
            ok, why = probe(k)
            if ok:
                say(f"ok: {why}; cached in {cache_dir()}")
                save_kernel(k)
                _prune(Path(k.binary).parent)
                return k
            say(f"it does not work here: {why}")
            reasons.append(f"Debian {suite}: {why}")
        raise UmlError("no user-mode-linux kernel works here:\n  " + "\n  ".join(reasons))


def _prune(keep: Path) -> None:
    """Remove older provisioned kernels (not the one just verified)."""
    for d in cache_dir().glob("uml-*"):
        if d != keep and d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
