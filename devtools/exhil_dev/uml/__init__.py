"""Run a command on a real Linux kernel with SocketCAN vcan, anywhere: user-mode-linux (UML).

Some kernels have no SocketCAN (``CONFIG_CAN`` off: some CI hosts, WSL2's stock kernel, containers
whose host kernel has no ``vcan`` module). UML is a Linux kernel built as an ordinary program; Debian
ships it with ``vcan.ko``. This module boots it with the host's own ``/`` as its root filesystem
(hostfs), loads ``vcan``, brings up ``vcan0`` (..``vcanN-1``), runs one command as root in the same
directory tree, streams the command's output back and exits with the command's exit code::

    python -m exhil_dev.uml [--vcan N] [--mem 1G] [--cwd DIR] [--timeout S] [--env K=V ...] -- CMD ARGS...
    python -m exhil_dev.uml --setup [--force]     # find or provision a kernel that works here
    python -m exhil_dev.uml --check               # 0: native vcan works; 2: UML needed and works; 1: neither

Exit codes of a run: the command's own; 124 if it ran past ``--timeout``; 125 if UML could not boot or
vcan could not be created (the reason and the kernel log's tail go to stderr); 130 on Ctrl-C.

Kernel choice (``--setup``, automatic on first run): a kernel already provisioned in the cache
(``$EXHIL_UML_DIR``, default ``~/.cache/excavator-hil/uml``), else the system ``linux.uml`` if a probe
boot works, else Debian's ``user-mode-linux`` package from sid (then forky), with a newer glibc
(trixie's ``libc6``) wired in by patchelf when the host's is too old. See docs/vcan-on-any-kernel.md.

The package: ``host`` (errors, cache, host programs), ``kernel`` (a kernel and where it is recorded),
``debian`` (Debian's archive), ``glibc`` (a newer glibc wired in), ``provision`` (``setup``), ``boot``
(one boot, one command), ``cli`` (the command line and ``run_in_uml``).
"""

from exhil_dev.uml.boot import EXIT_BOOT, EXIT_INTERRUPTED, EXIT_TIMEOUT, RunResult, probe, run_kernel
from exhil_dev.uml.cli import build_parser, check, main, run_in_uml
from exhil_dev.uml.host import UmlError, cache_dir, native_vcan
from exhil_dev.uml.kernel import Kernel, cached_kernel, system_kernel
from exhil_dev.uml.provision import setup

__all__ = ["EXIT_BOOT", "EXIT_INTERRUPTED", "EXIT_TIMEOUT", "Kernel", "RunResult", "UmlError", "build_parser",
           "cache_dir", "cached_kernel", "check", "main", "native_vcan", "probe", "run_in_uml", "run_kernel",
           "setup", "system_kernel"]
