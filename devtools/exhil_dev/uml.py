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
"""

from __future__ import annotations

import argparse
import codecs
import contextlib
import dataclasses
import hashlib
import io
import json
import lzma
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator, Mapping, Sequence, TextIO

EXIT_TIMEOUT = 124
EXIT_BOOT = 125
EXIT_INTERRUPTED = 130

BOOT_TIMEOUT = float(os.environ.get("EXHIL_UML_BOOT_TIMEOUT", "60"))  # s, from start to vcan up
MIRROR = os.environ.get("EXHIL_UML_MIRROR", "http://deb.debian.org/debian").rstrip("/")
#: suites to take user-mode-linux from, in order: ones new enough for AMX hosts (6.1 and 6.12 fail)
UML_SUITES = tuple(os.environ.get("EXHIL_UML_SUITES", "sid forky").split())
LIBC_SUITES = ("trixie", "forky", "sid")  # where to take a new enough glibc from, in order
SYSTEM_UML = ("/usr/bin/linux.uml", "/usr/bin/linux")
SYSTEM_MODULES = "/usr/lib/uml/modules"
STD_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
#: modules kept from Debian's package (plus what they depend on); the rest (~170 MB) is not extracted
KEEP_MODULES = re.compile(
    r"^kernel/(net/can/|drivers/net/can/|drivers/net/(dummy|veth|tun)\.ko$)"
)

# pid 1 inside UML. The host's / is the root fs, so every host path (the run dir, the cache, the
# project, python) is the same path inside. The init's environment comes from the kernel command
# line (EXHIL_RUN=...) and has no PATH.
INIT_SH = r"""#!/bin/sh
# exhil_dev.uml: pid 1 inside user-mode-linux
PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PATH
R="$EXHIL_RUN"
. "$R/conf.sh"
say() { echo "exhil-init: $*"; }
halt() {
    # poweroff(2) directly: a container's image may have no poweroff(8)
    "$EXHIL_PY" -c 'import ctypes,os; os.sync(); ctypes.CDLL(None).reboot(0x4321fedc)' 2>/dev/null
    poweroff -f -f 2>/dev/null
    echo o > /proc/sysrq-trigger 2>/dev/null
    exit 1
}
fail() { say "FAILED: $*"; echo "$*" > "$R/boot_error"; halt; }
say "init started"
mount -t proc proc /proc || fail "cannot mount /proc"
mount -t sysfs sysfs /sys || fail "cannot mount /sys"
# /dev is the guest's own devtmpfs (or the host's /dev through hostfs). Zenoh and python's
# multiprocessing want /dev/shm; ptys want /dev/pts. /tmp stays the host's (hostfs): shared.
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || say "warning: no /dev/shm"
mount -t devpts -o ptmxmode=0666,mode=0620,gid=5 devpts /dev/pts || say "warning: no /dev/pts"
[ -e /dev/ptmx ] || ln -s pts/ptmx /dev/ptmx
KV=$(uname -r)
[ -d "$EXHIL_MODROOT/lib/modules/$KV" ] || fail "no modules for kernel $KV in $EXHIL_MODROOT/lib/modules"
# kernel-triggered module loads (socket(AF_CAN) -> can.ko, ...) go through our modprobe wrapper
echo "$R/modprobe" > /proc/sys/kernel/modprobe
"$EXHIL_MODPROBE" -d "$EXHIL_MODROOT" -a can can-raw can-bcm vcan || fail "modprobe vcan failed (kernel $KV)"
"$EXHIL_IP" link set lo up
i=0
while [ "$i" -lt "$EXHIL_NVCAN" ]; do
    "$EXHIL_IP" link add dev "vcan$i" type vcan || fail "cannot create vcan$i"
    "$EXHIL_IP" link set up "vcan$i" || fail "cannot bring vcan$i up"
    i=$((i+1))
done
say "vcan0..vcan$((EXHIL_NVCAN-1)) up"
: > "$R/booted"
env -i /bin/sh "$R/cmd.sh" > "$R/out" 2> "$R/err" < /dev/null
echo $? > "$R/exit.part" && mv "$R/exit.part" "$R/exit"
say "command exited $(cat "$R/exit")"
halt
"""


class UmlError(RuntimeError):
    """UML cannot be set up or booted here; the message says why and what to do."""


def _say(msg: str) -> None:
    print(f"exhil-uml: {msg}", file=sys.stderr, flush=True)


def cache_dir() -> Path:
    d = os.environ.get("EXHIL_UML_DIR")
    return Path(d).expanduser() if d else Path.home() / ".cache" / "excavator-hil" / "uml"


# ---------------------------------------------------------------------------------------------
# kernels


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


def _save_kernel(k: Kernel) -> None:
    k.signature = _signature(k.binary)
    p = _kernel_json()
    tmp = p.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(dataclasses.asdict(k), indent=2) + "\n")
    tmp.replace(p)


def _release_of(binary: str) -> str:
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
                rel = _release_of(b)
            except UmlError:
                continue
            if (Path(SYSTEM_MODULES) / rel).is_dir():
                return Kernel(b, str(_modroot_for(Path(SYSTEM_MODULES), "system-modroot")),
                              rel, "system user-mode-linux package")
    return None


# ---------------------------------------------------------------------------------------------
# host tools


def _which(name: str) -> str | None:
    path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", ""), STD_PATH])
    return shutil.which(name, path=path)


def _apt_install(packages: Sequence[str]) -> bool:
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        return False
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    _say(f"installing {' '.join(packages)} (apt-get)")
    cmd = ["apt-get", "install", "-y", "-q", "--no-install-recommends", *packages]
    if subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode == 0:
        return True
    subprocess.run(["apt-get", "update", "-q"], env=env, stdout=subprocess.DEVNULL)
    return subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode == 0


def _tool(name: str, apt_package: str, why: str, extra_hint: str = "") -> str:
    p = _which(name)
    if p is None and _apt_install([apt_package]):
        p = _which(name)
    if p is None:
        hint = f"`sudo apt-get install {apt_package}`" + (f" or {extra_hint}" if extra_hint else "")
        raise UmlError(f"`{name}` is needed {why}; install it with {hint}")
    return p


def _guest_tools() -> dict[str, str]:
    """The host programs that the guest runs (it runs the host's own userland)."""
    return {
        "EXHIL_IP": _tool("ip", "iproute2", "to create vcan0 inside UML"),
        "EXHIL_MODPROBE": _tool("modprobe", "kmod", "to load vcan.ko inside UML"),
    }


def _check_platform() -> None:
    if sys.platform != "linux":
        raise UmlError(f"user-mode-linux runs on Linux hosts only (this is {sys.platform})")
    if platform.machine() not in ("x86_64", "amd64"):
        raise UmlError(f"Debian's user-mode-linux is x86_64 only (this is {platform.machine()})")


# ---------------------------------------------------------------------------------------------
# booting


@dataclasses.dataclass
class RunResult:
    code: int  # command's exit code, or EXIT_TIMEOUT / EXIT_BOOT / EXIT_INTERRUPTED
    reason: str = ""  # why, when it is not the command's own code
    kernel_log: str = ""  # UML's console (kernel messages and the init's), on failures
    seconds_boot: float = 0.0
    seconds_total: float = 0.0


def _memory_bytes(mem: str) -> int:
    m = re.fullmatch(r"(\d+)([kKmMgG]?)", mem.strip())
    if not m:
        raise UmlError(f"--mem {mem!r}: expected e.g. 512M or 1G")
    return int(m.group(1)) * {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30}[m.group(2).lower()]


def _uml_tmpdir(mem: int) -> str | None:
    """Where UML keeps its memory file: /dev/shm unless too small or noexec (Docker: 64 MB)."""
    if os.environ.get("TMPDIR"):
        return None  # the user chose
    for d in ("/dev/shm", tempfile.gettempdir()):
        try:
            st = os.statvfs(d)
        except OSError:
            continue
        if st.f_flag & os.ST_NOEXEC or not os.access(d, os.W_OK):
            continue
        if st.f_bavail * st.f_frsize >= mem:
            return d
    return None


def _run_dir() -> Path:
    base = tempfile.gettempdir()
    if " " in base or len(base) > 40:  # kernel command line and the mconsole socket path
        base = "/tmp"
    _sweep(Path(base))
    run = Path(tempfile.mkdtemp(prefix="exhil-uml-", dir=base))
    (run / "owner").write_text(f"{os.getpid()}\n")
    return run


def _sweep(base: Path) -> None:
    """Remove run dirs left by runners that were killed (-9): owner gone, older than a minute.
    Dirs kept on purpose after a boot failure are removed after a day."""
    now = time.time()
    for d in base.glob("exhil-uml-*"):
        try:
            age = now - d.stat().st_mtime
            pid = int((d / "owner").read_text())
        except (OSError, ValueError):
            continue
        if age < 60 or ((d / "kept").exists() and age < 86400):
            continue
        try:
            os.kill(pid, 0)
            continue  # still running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(d, ignore_errors=True)


def _guest_env(env: Mapping[str, str] | None) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k)}
    e.update(env or {})
    parts = [os.path.dirname(sys.executable)] + e.get("PATH", "").split(":") + STD_PATH.split(":")
    seen: list[str] = []
    for p in parts:
        if p and p not in seen:
            seen.append(p)
    e["PATH"] = ":".join(seen)
    e["EXHIL_IN_UML"] = "1"
    e.setdefault("PYTHONUNBUFFERED", "1")  # python's output streams live (--env PYTHONUNBUFFERED=)
    return e


def _set_pdeathsig() -> None:
    """In the UML child: die with the parent (no orphaned kernels if python is killed)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - best effort
        pass


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(Exception):
        proc.wait(timeout=10)


class _Tail:
    """Copy what a file grows by to a stream (the guest writes the file through hostfs)."""

    def __init__(self, path: Path, sink: BinaryIO | TextIO | None, keep: bool = False):
        self.path, self.sink, self.pos, self.data, self.keep = path, sink, 0, bytearray(), keep
        self.decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")

    def pump(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                chunk = f.read()
        except OSError:
            return
        if not chunk:
            return
        self.pos += len(chunk)
        if self.keep:
            self.data += chunk
        if self.sink is None:
            return
        try:
            buf = getattr(self.sink, "buffer", None)  # a text stream over bytes (sys.stdout)
            if buf is not None:
                self.sink.flush()
                buf.write(chunk)
                buf.flush()
            elif isinstance(self.sink, io.TextIOBase):
                self.sink.write(self.decoder.decode(chunk))
                self.sink.flush()
            else:
                self.sink.write(chunk)
                self.sink.flush()
        except (BrokenPipeError, ValueError):
            self.sink = None  # reader went away: keep running, stop copying


def _explain(kernel_log: str) -> str:
    if "ptrace set fp regs failed" in kernel_log or "set fp regs" in kernel_log:
        return (" -- this UML is too old for this CPU (AMX: the host's XSTATE is larger than the "
                "UML passes to PTRACE_SETREGSET); a newer one (Debian sid's) works: "
                "`python -m exhil_dev.uml --setup --force`")
    if "GLIBC_" in kernel_log and "not found" in kernel_log:
        return " -- the host's glibc is too old for this linux.uml (`--setup --force` patches one in)"
    if "Operation not permitted" in kernel_log and "ptrace" in kernel_log.lower():
        return " -- ptrace is not allowed here (container seccomp profile / ptrace_scope?)"
    return ""


def _boot(kernel: Kernel, command: Sequence[str], *, cwd: str, timeout: float | None,
          env: Mapping[str, str] | None, vcan: int, mem: str,
          stdout: BinaryIO | TextIO | None, stderr: BinaryIO | TextIO | None,
          verbose: bool = False, keep: bool = False, keep_failed: bool = True) -> RunResult:
    if not command:
        raise UmlError("no command given")
    if vcan < 1:
        raise UmlError("--vcan must be at least 1")
    if not os.path.isdir(cwd):
        raise UmlError(f"working directory {cwd} does not exist")
    mem_bytes = _memory_bytes(mem)
    tools = _guest_tools()
    run = _run_dir()
    t0 = time.monotonic()
    ok_to_remove = False
    proc: subprocess.Popen | None = None
    klog_path = run / "kernel.log"
    try:
        (run / "init.sh").write_text(INIT_SH)
        (run / "init.sh").chmod(0o755)
        conf = {"EXHIL_MODROOT": kernel.modroot, "EXHIL_NVCAN": str(vcan),
                "EXHIL_PY": sys.executable, **tools}
        (run / "conf.sh").write_text("".join(f"{k}={shlex.quote(v)}\n" for k, v in conf.items()))
        (run / "modprobe").write_text(
            f"#!/bin/sh\nexec {shlex.quote(tools['EXHIL_MODPROBE'])} "
            f"-d {shlex.quote(kernel.modroot)} \"$@\"\n")
        (run / "modprobe").chmod(0o755)
        guest_env = _guest_env(env)
        cmd_sh = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in sorted(guest_env.items()))
        cmd_sh += (f"cd {shlex.quote(cwd)} || {{ echo 'exhil-uml: cannot cd to the working "
                   f"directory inside UML' >&2; exit 125; }}\n"
                   f"exec {' '.join(shlex.quote(c) for c in command)}\n")
        (run / "cmd.sh").write_text(cmd_sh)
        for name in ("out", "err"):
            (run / name).touch()
        argv = [kernel.binary, f"mem={mem}", "root=/dev/root", "rootfstype=hostfs", "rootflags=/",
                "rw", f"init={run}/init.sh", "con=null", "con0=null,fd:1", "ssl=null",
                f"umid=exhil-{run.name[-8:]}", f"uml_dir={run}/", f"EXHIL_RUN={run}"]
        uml_env = dict(os.environ)
        tmp = _uml_tmpdir(mem_bytes)
        if tmp:
            uml_env["TMPDIR"] = tmp
        with open(klog_path, "wb") as klog:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=klog,
                                    stderr=subprocess.STDOUT, env=uml_env, cwd="/",
                                    start_new_session=True, preexec_fn=_set_pdeathsig)
        tails = [_Tail(run / "out", stdout), _Tail(run / "err", stderr)]
        ktail = _Tail(klog_path, sys.stderr if verbose else None, keep=True)
        booted_at: float | None = None
        result: RunResult | None = None
        while True:
            done = proc.poll() is not None
            for t in (*tails, ktail):
                t.pump()
            now = time.monotonic()
            if booted_at is None and (run / "booted").exists():
                booted_at = now
            if done:
                break
            if booted_at is None and now - t0 > BOOT_TIMEOUT:
                _kill_group(proc)
                result = RunResult(EXIT_BOOT, f"UML did not bring vcan up within {BOOT_TIMEOUT:.0f} s")
                break
            if booted_at is not None and timeout is not None and now - booted_at > timeout:
                _kill_group(proc)
                result = RunResult(EXIT_TIMEOUT, f"command timed out after {timeout:g} s; UML killed")
                break
            time.sleep(0.02 if booted_at is None or now - booted_at < 1 else 0.05)
        _kill_group(proc)  # helper processes UML may have left behind
        for t in (*tails, ktail):
            t.pump()
        klog_text = ktail.data.decode(errors="replace")
        if result is None:
            exit_file = run / "exit"
            if exit_file.exists():
                result = RunResult(int(exit_file.read_text().strip() or EXIT_BOOT))
            elif (run / "boot_error").exists():
                result = RunResult(EXIT_BOOT, (run / "boot_error").read_text().strip())
            elif booted_at is None:
                result = RunResult(EXIT_BOOT, f"UML exited (status {proc.returncode}) before vcan "
                                              f"came up" + _explain(klog_text))
            else:
                result = RunResult(EXIT_BOOT, f"UML died (status {proc.returncode}) while the "
                                              f"command ran, which gave no exit code")
        if result.code in (EXIT_BOOT, EXIT_TIMEOUT) and result.reason:
            result.kernel_log = klog_text
        result.seconds_boot = (booted_at - t0) if booted_at else 0.0
        result.seconds_total = time.monotonic() - t0
        ok_to_remove = not keep and not (keep_failed and result.reason and result.code == EXIT_BOOT)
        if not ok_to_remove:
            (run / "kept").touch()
            result.reason += f" (run dir kept: {run})" if result.reason else ""
        return result
    except KeyboardInterrupt:
        if proc is not None:
            _kill_group(proc)
        ok_to_remove = not keep
        return RunResult(EXIT_INTERRUPTED, "interrupted; UML killed")
    finally:
        if proc is not None and proc.poll() is None:
            _kill_group(proc)
        if ok_to_remove:
            shutil.rmtree(run, ignore_errors=True)


def _report(result: RunResult, tail_lines: int = 25) -> None:
    if not result.reason:
        return
    _say(result.reason)
    if result.code == EXIT_BOOT and result.kernel_log:
        all_lines = result.kernel_log.rstrip().splitlines()
        lines = all_lines[-tail_lines:]
        key = [x for x in all_lines[:-tail_lines]
               if re.search(r"panic|fail|error|exhil-init", x, re.IGNORECASE)][-10:]
        if key:
            lines = key + ["..."] + lines
        print("exhil-uml: --- kernel log (last lines) ---", file=sys.stderr)
        for line in lines:
            print(f"  | {line}", file=sys.stderr)
        sys.stderr.flush()


def probe(kernel: Kernel, *, quiet: bool = False) -> tuple[bool, str]:
    """Boot ``kernel`` and check that vcan0 is there. (ok, reason)."""
    out = io.BytesIO()
    try:
        r = _boot(kernel, ["ip", "-details", "link", "show", "vcan0"], cwd="/", timeout=30,
                  env=None, vcan=1, mem="256M", stdout=out, stderr=out, keep_failed=False)
    except UmlError as e:
        return False, str(e)
    text = out.getvalue().decode(errors="replace")
    if r.code == 0 and "vcan" in text:
        return True, f"booted in {r.seconds_boot:.1f} s, vcan0 up"
    if not quiet:
        _report(r, tail_lines=12)
    return False, r.reason or f"`ip link show vcan0` exited {r.code}: {text.strip()[:300]}"


# ---------------------------------------------------------------------------------------------
# provisioning from Debian's archive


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


def _http(url: str, timeout: float = 60):
    req = urllib.request.Request(url, headers={"User-Agent": "excavator-hil uml setup"})
    return urllib.request.urlopen(req, timeout=timeout)


_INDEX_CACHE: dict[tuple[str, str], dict[str, str] | None] = {}


def _find_package(suite: str, package: str) -> dict[str, str] | None:
    """The stanza of ``package`` in ``suite``'s main/binary-amd64 Packages index."""
    key = (suite, package)
    if key in _INDEX_CACHE:
        return _INDEX_CACHE[key]
    url = f"{MIRROR}/dists/{suite}/main/binary-amd64/Packages.xz"
    found: dict[str, str] | None = None
    try:
        resp = _http(url)
    except OSError as e:
        raise UmlError(f"cannot download {url}: {getattr(e, 'reason', e)}") from None
    with resp, lzma.open(resp, "rt", encoding="utf-8", errors="replace") as f:
        stanza: dict[str, str] = {}
        want = f"Package: {package}\n"
        inside = False
        for line in f:
            if line == "\n":
                if inside:
                    found = stanza
                    break
                continue
            if line.startswith("Package: "):
                inside = line == want
                stanza = {}
            if inside and not line.startswith(" ") and ":" in line:
                k, _, v = line.partition(":")
                stanza[k] = v.strip()
        else:
            if inside:
                found = stanza
    _INDEX_CACHE[key] = found
    return found


def _download(stanza: dict[str, str], dest: Path) -> Path:
    url = f"{MIRROR}/{stanza['Filename']}"
    out = dest / os.path.basename(stanza["Filename"])
    size = int(stanza.get("Size", "0"))
    _say(f"downloading {os.path.basename(url)} ({size / 1e6:.0f} MB)")
    h = hashlib.sha256()
    with _http(url, timeout=120) as resp, open(out, "wb") as f:
        while chunk := resp.read(1 << 20):
            h.update(chunk)
            f.write(chunk)
    if stanza.get("SHA256") and h.hexdigest() != stanza["SHA256"]:
        raise UmlError(f"{url}: SHA256 mismatch (got {h.hexdigest()})")
    return out


def _deb_data(deb: Path) -> tarfile.TarFile:
    """The data.tar.* member of a .deb (an ar archive), opened for reading."""
    name, data = "", b""
    with open(deb, "rb") as f:
        if f.read(8) != b"!<arch>\n":
            raise UmlError(f"{deb} is not a .deb")
        while hdr := f.read(60):
            name = hdr[:16].decode().strip().rstrip("/")
            size = int(hdr[48:58].decode().strip())
            if name.startswith("data.tar"):
                data = f.read(size)
                break
            f.seek(size + (size & 1), os.SEEK_CUR)
        else:
            raise UmlError(f"{deb} has no data.tar")
    if name.endswith(".zst"):  # Python's tarfile reads xz, gz, bz2; zstd needs the tool
        zstd = shutil.which("zstd")
        if not zstd:
            raise UmlError(f"{deb}: data is zstd-compressed; install zstd")
        data = subprocess.run([zstd, "-dc"], input=data, capture_output=True, check=True).stdout
        return tarfile.open(fileobj=io.BytesIO(data), mode="r:")
    return tarfile.open(fileobj=io.BytesIO(data), mode="r:*")


def _extract(deb: Path, dest: Path, keep=lambda name: True) -> list[str]:
    names = []
    with _deb_data(deb) as tar:
        members = []
        for m in tar:
            name = m.name.lstrip("./") if m.name not in (".", "./") else ""
            if not name or ".." in Path(name).parts or not keep(name):
                continue
            if (m.issym() or m.islnk()) and (m.linkname.startswith("/") or ".." in m.linkname):
                continue  # absolute links (/lib64/ld-linux...) are not needed
            if not (m.isfile() or m.isdir() or m.issym()):
                continue
            m.name = name
            members.append(m)
            names.append(name)
        kwargs = {"filter": "fully_trusted"} if hasattr(tarfile, "data_filter") else {}
        tar.extractall(dest, members=members, **kwargs)
    return names


def _glibc_tuple(v: str) -> tuple[int, ...]:
    m = re.match(r"(?:\d+:)?(\d+(?:\.\d+)*)", v)
    return tuple(int(x) for x in m.group(1).split(".")) if m else ()


def _host_glibc() -> tuple[int, ...]:
    try:
        return _glibc_tuple(os.confstr("CS_GNU_LIBC_VERSION").split()[-1])
    except (ValueError, OSError, AttributeError, IndexError):
        return ()  # musl or unknown: bring our own


def _required_glibc(stanza: dict[str, str]) -> tuple[int, ...]:
    m = re.search(r"libc6 \(>= ([^)]+)\)", stanza.get("Depends", ""))
    return _glibc_tuple(m.group(1)) if m else ()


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


def _provision_debian(suite: str, tried: set[str]) -> Kernel:
    stanza = _find_package(suite, "user-mode-linux")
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
    _say(f"Debian {suite}: user-mode-linux {version}")
    deb = _download(stanza, downloads)
    try:
        # the binary, the modules.* indexes and the CAN modules; then whatever they depend on
        mod_re = re.compile(r"usr/lib/uml/modules/[^/]+/(modules\.[a-z.]+|(kernel/.*))")

        def wanted(n: str) -> bool:
            m = mod_re.fullmatch(n)
            return n == "usr/bin/linux.uml" or bool(
                m and (m.group(2) is None or KEEP_MODULES.match(m.group(2))))

        _extract(deb, dest / "kernel", wanted)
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
            _extract(deb, dest / "kernel",
                     lambda n: n.startswith(prefix) and n[len(prefix):] in missing)
        missing = [m for m in keep if not (mods / rel / m).exists()]
        if missing:
            raise UmlError(f"{deb.name}: modules missing after extraction: {missing[:5]}")
    finally:
        deb.unlink(missing_ok=True)
    binary = dest / "linux"
    shutil.copy2(dest / "kernel" / "usr" / "bin" / "linux.uml", binary)
    (dest / "kernel" / "usr" / "bin" / "linux.uml").unlink()
    need = _required_glibc(stanza)
    host = _host_glibc()
    if need and host and host >= need:
        _say(f"host glibc {'.'.join(map(str, host))} is new enough, no patching")
    else:
        libc = None
        for lsuite in LIBC_SUITES:
            s = _find_package(lsuite, "libc6")
            if s and _glibc_tuple(s["Version"]) >= need:
                libc = s
                _say(f"host glibc {'.'.join(map(str, host)) or '?'} < "
                     f"{'.'.join(map(str, need))}: using libc6 {s['Version']} from Debian {lsuite}")
                break
        if libc is None:
            raise UmlError(f"no Debian libc6 >= {'.'.join(map(str, need))} found")
        patchelf = _tool("patchelf", "patchelf", "to run a linux.uml built for a newer glibc",
                         "`pip install patchelf`")
        ldeb = _download(libc, downloads)
        try:
            # linux.uml links libc.so.6 only (plus the dynamic loader)
            _extract(ldeb, dest / "libc", lambda n: re.fullmatch(
                r"usr/lib/x86_64-linux-gnu/(libc\.so\.6|ld-linux-x86-64\.so\.2)", n) is not None)
        finally:
            ldeb.unlink(missing_ok=True)
        libdir = dest / "libc" / "usr" / "lib" / "x86_64-linux-gnu"
        for lib in ("libc.so.6", "ld-linux-x86-64.so.2"):
            if not (libdir / lib).is_file():
                raise UmlError(f"{ldeb.name}: no {lib} in usr/lib/x86_64-linux-gnu")
        subprocess.run([patchelf, "--set-interpreter", str(libdir / "ld-linux-x86-64.so.2"),
                        "--set-rpath", str(libdir), str(binary)], check=True)
    rel = _release_of(str(binary))
    modroot = dest / "modroot"
    (modroot / "lib").mkdir(parents=True)
    (modroot / "lib" / "modules").symlink_to(mods)
    return Kernel(str(binary), str(modroot), rel, f"Debian {suite} user-mode-linux {version}")


def setup(force: bool = False, *, allow_download: bool = True) -> Kernel:
    """Find (or provision) a UML kernel that boots here and brings vcan0 up. Cached."""
    _check_platform()
    if not force and (k := cached_kernel()) is not None:
        return k  # no lock: the cache may be read-only (pre-seeded)
    with _setup_lock():
        if not force and (k := cached_kernel()) is not None:
            return k  # another process set it up while we waited
        _guest_tools()  # fail early with a clear message (and install them when root)
        reasons = []
        k = system_kernel()
        if k is not None:
            _say(f"probing {k.describe()}")
            ok, why = probe(k, quiet=True)
            if ok:
                _say(f"ok: {why}")
                _save_kernel(k)
                return k
            _say(f"system linux.uml does not work here: {why}")
            reasons.append(f"system linux.uml: {why}")
        if not allow_download:
            raise UmlError("no working UML kernel; run `python -m exhil_dev.uml --setup`")
        tried: set[str] = set()
        for suite in UML_SUITES:
            try:
                k = _provision_debian(suite, tried)
            except (UmlError, OSError, subprocess.CalledProcessError, tarfile.TarError) as e:
                _say(f"Debian {suite}: {e}")
                reasons.append(f"Debian {suite}: {e}")
                continue
            _say(f"probing {k.describe()}")
            ok, why = probe(k)
            if ok:
                _say(f"ok: {why}; cached in {cache_dir()}")
                _save_kernel(k)
                _prune(Path(k.binary).parent)
                return k
            _say(f"it does not work here: {why}")
            reasons.append(f"Debian {suite}: {why}")
        raise UmlError("no user-mode-linux kernel works here:\n  " + "\n  ".join(reasons))


def _prune(keep: Path) -> None:
    """Remove older provisioned kernels (not the one just verified)."""
    for d in cache_dir().glob("uml-*"):
        if d != keep and d.is_dir():
            shutil.rmtree(d, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# public API


def run_in_uml(command: Sequence[str], cwd: str | os.PathLike | None = None,
               timeout: float | None = None, env: Mapping[str, str] | None = None, *,
               vcan: int = 1, mem: str = "1G", stdout: BinaryIO | TextIO | None = None,
               stderr: BinaryIO | TextIO | None = None, verbose: bool = False) -> int:
    """Run ``command`` inside UML with vcan0..vcan{vcan-1} up; return its exit code.

    Its stdout/stderr are streamed to ``stdout``/``stderr`` (default: this process's). ``env`` adds
    to (overrides) this process's environment, which the command inherits. Returns 124 on timeout
    (measured from the command's start), 125 when UML or vcan did not come up (reason on stderr).
    """
    try:
        kernel = setup()
        r = _boot(kernel, list(command), cwd=os.path.abspath(cwd or os.getcwd()), timeout=timeout,
                  env=env, vcan=vcan, mem=mem, stdout=sys.stdout if stdout is None else stdout,
                  stderr=sys.stderr if stderr is None else stderr, verbose=verbose,
                  keep=bool(os.environ.get("EXHIL_UML_KEEP")))
    except (UmlError, OSError) as e:
        _say(f"UML not started: {e}")
        return EXIT_BOOT
    _report(r)
    if verbose:
        _say(f"vcan up after {r.seconds_boot:.2f} s; total {r.seconds_total:.2f} s; exit {r.code}")
    return r.code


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
    ip = _which("ip")
    if os.geteuid() != 0 or ip is None:
        return False, "SocketCAN works but vcan0 does not exist (create it as root: " \
                      "`ip link add dev vcan0 type vcan && ip link set up vcan0`)"
    if (m := _which("modprobe")):
        subprocess.run([m, "vcan"], capture_output=True)
    r = subprocess.run([ip, "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True,
                       text=True)
    if r.returncode != 0:
        return False, f"SocketCAN works but vcan0 cannot be created: {r.stderr.strip()}"
    subprocess.run([ip, "link", "set", "up", "vcan0"], capture_output=True)
    return True, "SocketCAN works; created vcan0"


def check() -> int:
    ok, why = native_vcan()
    if ok:
        print(f"native: {why}")
        return 0
    print(f"native: {why}")
    try:
        k = setup()
        ok, why2 = probe(k)
    except (UmlError, OSError) as e:
        print(f"uml: {e}")
        return 1
    if ok:
        print(f"uml: works with {k.describe()}: {why2}")
        return 2
    print(f"uml: {k.describe()} does not work: {why2} (try `python -m exhil_dev.uml --setup --force`)")
    return 1


def _parse_env(items: Iterable[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            raise SystemExit(f"--env {it!r}: expected NAME=VALUE")
        out[k] = v
    return out


def _env_item(text: str) -> str:
    k, sep, _ = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    return text


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= n <= 64:
        raise argparse.ArgumentTypeError(f"{text!r} must be within 1 .. 64")
    return n


_count.bounds = (1, 64, False)
_count.kind = int


def _seconds(text: str) -> float:
    import math
    try:
        s = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(s) and 0 < s <= 86400 * 7):
        raise argparse.ArgumentTypeError(f"{text!r} must be above 0 and at most 604800 s")
    return s


_seconds.bounds = (0, 86400 * 7, True)
_seconds.kind = float


class _OneLineParser(argparse.ArgumentParser):
    """A wrong argument in one line and exit code 2, as every exhil command answers."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(prog: str = "python -m exhil_dev.uml") -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog=prog, description="Run a command on a user-mode-linux kernel with SocketCAN vcan up "
        "(for hosts, WSL2 and containers without vcan).",
        epilog="exit status: the command's; 124 timeout; 125 UML/vcan did not come up. "
               "Cache: $EXHIL_UML_DIR (default ~/.cache/excavator-hil/uml).")
    p.add_argument("--setup", action="store_true", help="find or provision a working kernel, then exit")
    p.add_argument("--force", action="store_true", help="with --setup: ignore the cached kernel")
    p.add_argument("--check", action="store_true",
                   help="exit 0 if native vcan works, 2 if UML is needed and works, 1 if neither")
    p.add_argument("--vcan", type=_count, default=1, metavar="N", help="create vcan0..vcanN-1 (1)")
    p.add_argument("--mem", default="1G", help="UML memory (1G)")
    p.add_argument("--cwd", default=None, metavar="DIR", help="working directory (current)")
    p.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                   help="kill the command after S seconds (exit 124)")
    p.add_argument("--env", action="append", default=[], metavar="K=V", type=_env_item, help="set for the command")
    p.add_argument("-v", "--verbose", action="store_true", help="show the kernel's console too")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    return p


def main(argv: Sequence[str] | None = None, prog: str = "python -m exhil_dev.uml") -> int:
    args = build_parser(prog).parse_args(argv)
    cmd = list(args.command)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if args.check:
        return check()
    if args.setup:
        try:
            k = setup(force=args.force)
        except (UmlError, OSError) as e:
            _say(str(e))
            return 1
        print(f"exhil-uml: kernel: {k.describe()}")
        return 0
    if not cmd:
        build_parser(prog).print_usage(sys.stderr)
        _say("no command given (use: -- COMMAND ARGS...)")
        return 2

    def _term(signum, frame):  # a killed runner must not leave a kernel running
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not in the main thread
        signal.signal(signal.SIGTERM, _term)
    return run_in_uml(cmd, cwd=args.cwd, timeout=args.timeout, env=_parse_env(args.env),
                      vcan=args.vcan, mem=args.mem, verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
