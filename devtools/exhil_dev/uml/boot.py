"""Booting UML with the host's own / as its root filesystem (hostfs), vcan loaded and vcan0.. up, one command
run as root in the same directory tree; its output streamed back, its exit code, or why it did not run.
"""

from __future__ import annotations

import codecs
import contextlib
import dataclasses
import io
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import BinaryIO, Mapping, Sequence, TextIO

from exhil_dev.uml.host import STD_PATH, UmlError, guest_tools, say
from exhil_dev.uml.kernel import Kernel

EXIT_TIMEOUT = 124
EXIT_BOOT = 125
EXIT_INTERRUPTED = 130

BOOT_TIMEOUT = float(os.environ.get("EXHIL_UML_BOOT_TIMEOUT", "60"))  # s, from start to vcan up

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


def run_kernel(kernel: Kernel, command: Sequence[str], *, cwd: str, timeout: float | None,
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
    tools = guest_tools()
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


def report(result: RunResult, tail_lines: int = 25) -> None:
    if not result.reason:
        return
    say(result.reason)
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
        r = run_kernel(kernel, ["ip", "-details", "link", "show", "vcan0"], cwd="/", timeout=30,
                       env=None, vcan=1, mem="256M", stdout=out, stderr=out, keep_failed=False)
    except UmlError as e:
        return False, str(e)
    text = out.getvalue().decode(errors="replace")
    if r.code == 0 and "vcan" in text:
        return True, f"booted in {r.seconds_boot:.1f} s, vcan0 up"
    if not quiet:
        report(r, tail_lines=12)
    return False, r.reason or f"`ip link show vcan0` exited {r.code}: {text.strip()[:300]}"
