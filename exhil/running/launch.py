"""The one place that starts, watches and stops the processes of a run: nodes (`exhil plant|ecu|gateway`),
helper processes and the benchmarks' listeners and load.

Every process started here
- dies with its parent: PR_SET_PDEATHSIG (SIGTERM, which a node takes as a graceful stop; SIGKILL for
  the warm launcher's forks), so that no orphan keeps talking on the bus after its tool was killed;
- is a process group of its own where asked (`session=True`, the default for nodes): a stop reaches
  whatever it started, and the terminal's Ctrl-C reaches only the tool, which stops it in order;
- logs to a file of its own (stdout and stderr), whose last line says why it ended;
- ends, when it ends early, in one line: "the plant process exited with code 1: <its last log line>
  (its log: PATH)" (`Process.exit_reason`, `Group.first_exit`).

Two ways to start a node: `start_node` execs a fresh `python -m exhil.cli ...` (1-2 s of imports), and a
`WarmLauncher` forks it from a warm process that has imported everything once (0.1 s a start: the
lifecycle sequences and the fault matrix restart nodes dozens of times). Both give the same interface
(pid, poll, wait, returncode, stop, exit_reason). The warm process is exhil/running/launch_warm.py.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PR_SET_PDEATHSIG = 1
# resolved here, in the parent: the pre-exec hook of a child then runs no import and no lookup
try:
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):          # not Linux: no parent-death signal
    _PRCTL = None


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """In a child: the kernel sends it `sig` when its parent (the thread that started it) ends."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, int(sig))


def _pdeathsig_term() -> None:             # the pre-exec hook of every child started with die_with_parent
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGTERM))


def last_log_line(log: Path | None) -> str:
    try:
        lines = [ln for ln in Path(log).read_text(errors="replace").splitlines() if ln.strip()]
    except (OSError, TypeError):
        return "(no log)"
    return lines[-1].strip() if lines else "(no output)"


def exit_line(name: str, code: int, log: Path | None) -> str:
    """Why a process ended, in one line: its code, the last line of its log, where the log is."""
    where = f" (its log: {log})" if log is not None else ""
    return f"the {name} process exited with code {code}: {last_log_line(log)}{where}"


class _Stoppable:
    """What every started process offers beside Popen's poll/wait: stop, signal, exit_reason."""

    name: str
    log: Path | None
    own_group: bool

    def signal_all(self, sig: int) -> None:
        """`sig` to the process (to its whole group when it has one of its own)."""
        try:
            if self.own_group:
                os.killpg(self.pid, sig)
            else:
                os.kill(self.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 5.0, sig: int = signal.SIGTERM) -> int | None:
        """`sig` (a graceful stop), then SIGKILL if it has not ended after `timeout` s; its exit code."""
        if self.poll() is None:
            self.signal_all(sig)
            self.wait_or_kill(timeout)
        return self.returncode

    def wait_or_kill(self, timeout: float) -> int:
        """Wait for it to end (signalled already: a second SIGTERM would cut its goodbye short); SIGKILL
        after `timeout` s."""
        try:
            return self.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.signal_all(signal.SIGKILL)
            return self.wait()

    def exit_reason(self) -> str | None:
        """None while it runs; else one line: its code, its last log line, its log."""
        code = self.poll()
        return None if code is None else exit_line(self.name, code, self.log)


class Process(subprocess.Popen, _Stoppable):
    """A child process started by `spawn`: a subprocess.Popen with its name, its log and `stop()`."""

    def __init__(self, cmd, *, name: str, log: Path | None, own_group: bool, **kw):
        self.name, self.log, self.own_group = name, (Path(log) if log is not None else None), own_group
        super().__init__(cmd, **kw)


def spawn(cmd: list[str], *, name: str | None = None, log: Path | None = None, session: bool = True,
          die_with_parent: bool = True, **popen) -> Process:
    """Start `cmd`. log: its stdout and stderr go to this file (else as `popen` says). session: a
    process group of its own. die_with_parent: PR_SET_PDEATHSIG SIGTERM (a child that sets it itself,
    started from a process with threads, says False: exhil/running/helper_process.py)."""
    name = name or Path(cmd[0]).name
    fh = None
    if log is not None:
        fh = open(log, "w")
        popen.setdefault("stdout", fh)
        popen.setdefault("stderr", subprocess.STDOUT)
    if die_with_parent:
        popen["preexec_fn"] = _pdeathsig_term
    try:
        return Process(cmd, name=name, log=log, own_group=session, start_new_session=session, **popen)
    finally:
        if fh is not None:
            fh.close()                        # the child holds its own descriptor


def python(*args: str, **kw) -> Process:
    """`python ARGS` in this interpreter (a module with -m, a script with -c)."""
    name = kw.pop("name", None) or next((a for a in args if not a.startswith("-")), "python")
    return spawn([sys.executable, *args], name=name, **kw)


def start_node(name: str, argv: list[str], log: Path, **kw) -> Process:
    """`exhil ARGV` (a node: plant, ecu run, gateway, ...) as a fresh process, logging to `log`."""
    return spawn([sys.executable, "-m", "exhil.cli", *argv], name=name, log=log, **kw)


def cpu_hogs(n: int) -> list[Process]:
    """`n` processes that only spin: a loaded host, for the tests and soaks that must hold on one."""
    return [python("-c", "while True: pass", name="hog", session=False) for _ in range(n)]


class Group:
    """The named node processes of one run, each logging to LOG_DIR/NAME.log; started fresh, or forked
    from a warm launcher where one is given."""

    def __init__(self, log_dir: Path, warm: "WarmLauncher | None" = None):
        self.log_dir = Path(log_dir)
        self.warm = warm
        self.procs: dict[str, Process | Forked] = {}

    def start(self, name: str, argv: list[str]):
        log = self.log_dir / f"{name}.log"
        p = self.warm.start(name, argv, log) if self.warm is not None else start_node(name, argv, log)
        self.procs[name] = p
        return p

    def __getitem__(self, name: str):
        return self.procs[name]

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout: float = 10.0) -> None:
        """`sig` to one of them, then wait until it has ended (SIGKILL after `timeout` s)."""
        p = self.procs.get(name)
        if p is not None:
            p.stop(timeout=timeout, sig=sig)

    def first_exit(self) -> str | None:
        """One line on the first of them that has ended (its code, its last log line), else None."""
        for p in self.procs.values():
            why = p.exit_reason()
            if why is not None:
                return why
        return None

    def stop_all(self, timeout: float = 10.0) -> None:
        """SIGTERM to all at once (each says goodbye), then wait; SIGKILL what has not ended by then."""
        running = [p for p in self.procs.values() if p.poll() is None]
        for p in running:
            p.signal_all(signal.SIGTERM)
        end = time.monotonic() + timeout
        for p in running:
            p.wait_or_kill(max(0.0, end - time.monotonic()))

    def log(self, name: str, tail: int = 2000) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace")[-tail:] if path.exists() else ""


# ============================================================================ the warm launcher
class WarmLauncher:
    """Node processes on request, forked from a warm process (its modules imported, the compiled plant
    loaded): each fork is a process of its own (own session, own log) with only its fresh state. The
    forks die with the launcher (SIGKILL), which dies with this process."""

    def __init__(self):
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.proc = python("-m", "exhil.running.launch_warm", name="launcher", session=False, stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, bufsize=1, env=env)
        ready = self.proc.stdout.readline()
        if ready.strip() != "ready":
            raise RuntimeError(f"the node launcher did not start: {ready!r}")

    def _ask(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def spawn(self, argv: list[str], log: Path) -> int:
        """Fork `exhil ARGV`; its pid."""
        return self._ask(op="spawn", argv=argv, log=str(log))["pid"]

    def returncode(self, pid: int) -> int | None:
        return self._ask(op="poll", pid=pid)["rc"]

    def start(self, name: str, argv: list[str], log: Path) -> "Forked":
        return Forked(self, self.spawn(argv, log), name, Path(log))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class Forked(_Stoppable):
    """A node the warm launcher forked, with the part of Popen's interface the tools use."""

    own_group = True

    def __init__(self, launcher: WarmLauncher, pid: int, name: str = "node", log: Path | None = None):
        self.launcher, self.pid, self.name, self.log, self.returncode = launcher, pid, name, log, None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self.launcher.returncode(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() > end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.005)
        return self.returncode
