"""A UML kernel: its binary, its modules, where it came from; the one a past `--setup` recorded in the cache,
and the system's own (Debian's user-mode-linux package installed on the host).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
from pathlib import Path

from exhil_dev.uml.host import UmlError, cache_dir

SYSTEM_UML = ("/usr/bin/linux.uml", "/usr/bin/linux")
SYSTEM_MODULES = "/usr/lib/uml/modules"


@dataclasses.dataclass
class Kernel:
    binary: str  # the linux.uml to run
    modroot: str  # modprobe -d root: holds lib/modules/<release>/
    release: str  # uname -r of the kernel
    source: str  # "system" or "debian sid 7.2um1" ...
    signature: str = ""  # size:mtime of the binary when it was verified

    def describe(self) -> str:
        return f"{self.source} (Linux {self.release}, {self.binary})"


def _signature(path: str) -> str:
    st = os.stat(path)
    return f"{st.st_size}:{int(st.st_mtime)}"


def _kernel_json() -> Path:
    return cache_dir() / "kernel.json"


def cached_kernel() -> Kernel | None:
    """The kernel recorded by a past --setup, if its files are still there and unchanged."""
    try:
        k = Kernel(**json.loads(_kernel_json().read_text()))
        if _signature(k.binary) != k.signature:
            return None
        if not (Path(k.modroot) / "lib" / "modules" / k.release).is_dir():
            return None
        return k
    except (OSError, ValueError, TypeError):
        return None


def save_kernel(k: Kernel) -> None:
    k.signature = _signature(k.binary)
    p = _kernel_json()
    tmp = p.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(dataclasses.asdict(k), indent=2) + "\n")
    tmp.replace(p)


def release_of(binary: str) -> str:
    try:
        out = subprocess.run([binary, "--version"], capture_output=True, text=True, timeout=20,
                             stdin=subprocess.DEVNULL).stdout.strip()
    except (OSError, subprocess.TimeoutExpired) as e:
        raise UmlError(f"{binary} does not run: {e}") from None
    if not re.fullmatch(r"\d+\.\d+\S*", out):
        raise UmlError(f"{binary} --version printed {out[:200]!r}, not a kernel release")
    return out


def _modroot_for(modules_dir: Path, name: str) -> Path:
    """A directory D with D/lib/modules -> modules_dir, for ``modprobe -d D`` (no host changes)."""
    root = cache_dir() / name
    link = root / "lib" / "modules"
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        if link.is_symlink() and os.readlink(link) == str(modules_dir):
            return root
        link.unlink()
    link.symlink_to(modules_dir)
    return root


def system_kernel() -> Kernel | None:
    for b in SYSTEM_UML:
        if os.access(b, os.X_OK) and Path(SYSTEM_MODULES).is_dir():
            try:
                rel = release_of(b)
            except UmlError:
                continue
            if (Path(SYSTEM_MODULES) / rel).is_dir():
                return Kernel(b, str(_modroot_for(Path(SYSTEM_MODULES), "system-modroot")),
                              rel, "system user-mode-linux package")
    return None
