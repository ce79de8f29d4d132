"""A helper process for a loop's process: the work that must not run in the loop's process (Zenoh,
files) runs in a child that dies with it.

    helper = Helper.start("exhil.telemetry.publish.pubproc")      # python -P -m exhil.telemetry.publish.pubproc PARENT_PID
    reply = helper.call({"op": "open", ...}, timeout=30)  # one JSON line out, one JSON line back
    helper.stop()                                          # its stdin closes: it finishes and exits

The parent and the child talk over the child's stdin and stdout, one JSON object per line, outside
the loop (set-up, binding a node, closing). The child (`child_main`) ends

- when its stdin reaches end of file: the parent closed it, or the parent died (the kernel closes
  its end of the pipe, however it died);
- on SIGTERM from PR_SET_PDEATHSIG once the parent is gone. Linux sends that signal when the *thread*
  that started the child ends, so the child checks that its parent really changed before it exits.
  Any other SIGTERM and SIGINT (Ctrl-C reaches the whole process group) are ignored while the parent
  lives: the parent ends its helper in order, through the pipe, so that nothing is lost.

The child is started with no preexec_fn (not safe with threads in the parent): it sets its own
PR_SET_PDEATHSIG first thing and checks that its parent is still the one that started it. It moves
off the parent's CPUs when the parent's loop is pinned to some (`exhil run --cpu`), then and later
(`leave_parent_cpus`): the loop keeps its CPU.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time


class HelperError(RuntimeError):
    """The helper process did not answer, or died."""


class Helper:
    def __init__(self, proc: subprocess.Popen, name: str):
        self.proc = proc
        self.name = name
        self._buf = b""
        self._lock = threading.Lock()

    @classmethod
    def start(cls, module: str, *args: str) -> "Helper":
        env = dict(os.environ)
        # the child imports this tree as the parent does (a checkout run without installing)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # -P: not the current directory first on sys.path, but this tree (PYTHONPATH): the child runs the
        # code its parent runs, wherever it was started from
        from exhil.running.launch import python
        # no pre-exec hook (this process may have threads): the child sets its parent-death signal itself
        proc = python("-P", "-m", module, str(os.getpid()), *args, name=module, session=False, die_with_parent=False,
                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True)
        return cls(proc, module)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, msg: dict) -> None:
        try:
            self.proc.stdin.write(json.dumps(msg).encode() + b"\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError) as exc:
            raise HelperError(f"{self.name} is gone ({exc})") from None

    def recv(self, timeout: float) -> dict:
        fd = self.proc.stdout.fileno()
        end = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = end - time.monotonic()
            if left <= 0:
                raise HelperError(f"{self.name} did not answer within {timeout:.0f} s")
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise HelperError(f"{self.name} exited (code {self.proc.wait()})")
                self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return json.loads(line)

    def call(self, msg: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            self.send(msg)
            return self.recv(timeout)

    def stop(self, timeout: float = 10.0) -> int:
        """Close its stdin (it finishes and exits); kill it if it has not exited after `timeout` s."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
        finally:
            self.proc.stdout.close()


# ---------------------------------------------------------------------------- in the child
def child_setup() -> int:
    """First thing in the child: die with the parent, ignore its signals, leave its CPUs. Returns the
    parent's pid (argv[1])."""
    parent = int(sys.argv[1])
    from exhil.running.launch import die_with_parent
    die_with_parent(signal.SIGTERM)
    if os.getppid() != parent:          # it died before the line above
        os._exit(0)

    def on_term(signum, frame):
        if os.getppid() != parent:
            os._exit(0)
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    leave_parent_cpus(parent)
    return parent


def leave_parent_cpus(parent: int) -> None:
    """If the parent's loop is pinned to some CPUs (`--cpu`), run on the others (called at the start
    and now and then: a loop may pin itself after its helper started)."""
    try:
        pinned = os.sched_getaffinity(parent)      # the parent's main thread, the one that runs the loop
        online = set(range(os.cpu_count() or 1))
        others = online - pinned
        if others and pinned != online and os.sched_getaffinity(0) != others:
            os.sched_setaffinity(0, others)
    except (ValueError, OSError, AttributeError):
        pass


class ParentLink:
    """The child's end: JSON lines from stdin (`poll`), replies on stdout (`reply`)."""

    def __init__(self):
        self.fd = sys.stdin.fileno()
        # replies go to a copy of stdout; stdout itself becomes stderr, so that nothing else the
        # process prints (a library, a warning) can corrupt the replies
        sys.stdout.flush()
        self.out = os.fdopen(os.dup(1), "wb")
        os.dup2(2, 1)
        self._buf = b""
        self.closed = False

    def poll(self, timeout: float) -> list[dict]:
        """The messages that arrive within `timeout` s (returns at the first that does; [] if none)."""
        if self.closed:
            time.sleep(max(timeout, 0.0))
            return []
        r, _, _ = select.select([self.fd], [], [], max(timeout, 0.0))
        if r:
            chunk = os.read(self.fd, 65536)
            if not chunk:
                self.closed = True
            self._buf += chunk
        out = []
        while b"\n" in self._buf:
            line, _, self._buf = self._buf.partition(b"\n")
            if line.strip():
                out.append(json.loads(line))
        return out

    def reply(self, msg: dict) -> None:
        try:
            self.out.write(json.dumps(msg, default=str).encode() + b"\n")
            self.out.flush()
        except (BrokenPipeError, OSError):
            self.closed = True
