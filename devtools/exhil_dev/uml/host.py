"""The host side of the UML runner: its error and messages, its cache, the host programs it needs (installed
with apt-get when root), and whether SocketCAN vcan works here natively.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Sequence

STD_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


class UmlError(RuntimeError):
    """UML cannot be set up or booted here; the message says why and what to do."""


def say(msg: str) -> None:
    print(f"exhil-uml: {msg}", file=sys.stderr, flush=True)


def cache_dir() -> Path:
    d = os.environ.get("EXHIL_UML_DIR")
    return Path(d).expanduser() if d else Path.home() / ".cache" / "excavator-hil" / "uml"


def which(name: str) -> str | None:
    path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", ""), STD_PATH])
    return shutil.which(name, path=path)


def _apt_install(packages: Sequence[str]) -> bool:
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        return False
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    say(f"installing {' '.join(packages)} (apt-get)")
    cmd = ["apt-get", "install", "-y", "-q", "--no-install-recommends", *packages]
    if subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode == 0:
        return True
    subprocess.run(["apt-get", "update", "-q"], env=env, stdout=subprocess.DEVNULL)
    return subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode == 0


def tool(name: str, apt_package: str, why: str, extra_hint: str = "") -> str:
    p = which(name)
    if p is None and _apt_install([apt_package]):
        p = which(name)
    if p is None:
        hint = f"`sudo apt-get install {apt_package}`" + (f" or {extra_hint}" if extra_hint else "")
        raise UmlError(f"`{name}` is needed {why}; install it with {hint}")
    return p


def guest_tools() -> dict[str, str]:
    """The host programs that the guest runs (it runs the host's own userland)."""
    return {
        "EXHIL_IP": tool("ip", "iproute2", "to create vcan0 inside UML"),
        "EXHIL_MODPROBE": tool("modprobe", "kmod", "to load vcan.ko inside UML"),
    }


def check_platform() -> None:
    if sys.platform != "linux":
        raise UmlError(f"user-mode-linux runs on Linux hosts only (this is {sys.platform})")
    if platform.machine() not in ("x86_64", "amd64"):
        raise UmlError(f"Debian's user-mode-linux is x86_64 only (this is {platform.machine()})")


def native_vcan() -> tuple[bool, str]:
    """Does SocketCAN vcan work on this kernel as it is? (ok, reason)."""
    import socket

    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
    except (OSError, AttributeError) as e:
        return False, f"no SocketCAN in this kernel (socket(AF_CAN): {e})"
    if Path("/sys/class/net/vcan0").exists():
        return True, "SocketCAN works and vcan0 exists"
    ip = which("ip")
    if os.geteuid() != 0 or ip is None:
        return False, "SocketCAN works but vcan0 does not exist (create it as root: " \
                      "`ip link add dev vcan0 type vcan && ip link set up vcan0`)"
    if (m := which("modprobe")):
        subprocess.run([m, "vcan"], capture_output=True)
    r = subprocess.run([ip, "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True,
                       text=True)
    if r.returncode != 0:
        return False, f"SocketCAN works but vcan0 cannot be created: {r.stderr.strip()}"
    subprocess.run([ip, "link", "set", "up", "vcan0"], capture_output=True)
    return True, "SocketCAN works; created vcan0"
