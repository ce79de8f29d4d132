"""Real-time set-up of a node process: SCHED_FIFO priority, CPU affinity, locked memory, a frozen
garbage collector; and the checks that say whether this machine can give the 1 kHz loop what it needs.

    report = apply_realtime(priority=80, cpus=[2], lock_memory=True, freeze_gc=True)
    report.log(log)                  # one line per item: applied, or refused and why
                                     # (`add_realtime_args(parser)`: the same as command-line flags)
    try:
        gateway.run(clock)
    finally:
        report.restore()             # the collector back on (and a full collection), after the loop

Every item is optional and none of them is needed on the bench. Where one is not permitted (no
CAP_SYS_NICE, RLIMIT_RTPRIO 0, a container without an RT budget, RLIMIT_MEMLOCK too small, not Linux),
`apply_realtime` says so in one warning line and carries on: it never raises for a refusal. It raises
only for arguments that are wrong whatever the machine (a priority outside 1..99, an empty CPU list).

What applies to what (Linux):
- priority and affinity are per *thread*: they are set on the calling thread, the one that runs the
  loop. SCHED_RESET_ON_FORK is set with the priority, so threads and processes created later (the
  plant and ECU children of `exhil run`, the telemetry publisher and the frame-log writer) do not
  inherit SCHED_FIFO; they do inherit the CPU affinity (the helper processes move off it by
  themselves, exhil/running/helper_process.py).
- mlockall(MCL_CURRENT | MCL_FUTURE) is per process: no page of it is paged out, none faults in from
  disk in the loop. It is not inherited by child processes. With a finite RLIMIT_MEMLOCK and without
  CAP_IPC_LOCK it is refused up front: once the locked size reached the limit, every later allocation
  (a numpy array, a frame) would fail.
- the garbage collector: a full collection first, then `gc.freeze()` (everything alive now moves to a
  permanent generation the collector never scans) and `gc.disable()`: no collection pause of several ms
  can land in a tick. Reference counting still frees all acyclic garbage at once, which is nearly all
  the loop makes (hil_tests/test_rt.py measures it); cyclic garbage waits for `restore()`, which
  unfreezes, re-enables and collects, outside the loop.

`realtime_checks()` lists what to look at on a machine before trusting the loop's timing: the limits,
the capabilities, the RT throttling, CPU isolation, the frequency governor, the kernel's preemption
model, the timer slack. docs/hardware.md explains each.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno as _errno
import gc
import glob
import os
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path

# capability bit numbers (linux/capability.h)
CAP_NET_ADMIN = 12
CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23

_MCL = {  # (MCL_CURRENT, MCL_FUTURE): asm-generic values, except where the architecture has its own
    "default": (1, 2),
    "alpha": (0x2000, 0x4000), "ppc": (0x2000, 0x4000), "ppc64": (0x2000, 0x4000),
    "ppc64le": (0x2000, 0x4000), "sparc": (0x2000, 0x4000), "sparc64": (0x2000, 0x4000),
}


@dataclass
class RealtimeReport:
    """What `apply_realtime` did: `applied` and `refused` hold one line each, for the log."""

    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    priority: int | None = None          # the SCHED_FIFO priority in force (read back), or None
    cpus: list[int] | None = None        # the affinity in force (read back) if one was asked for
    memory_locked: bool = False
    gc_frozen: bool = False
    _gc_was_enabled: bool = True

    @property
    def ok(self) -> bool:
        """Everything asked for was applied."""
        return not self.refused

    def lines(self) -> list[str]:
        return [f"real-time: {a}" for a in self.applied] + [f"real-time: NOT applied: {r}" for r in self.refused]

    def log(self, logger) -> None:
        for a in self.applied:
            logger.info("real-time: %s", a)
        for r in self.refused:
            logger.warning("real-time: NOT applied: %s", r)

    def restore(self) -> None:
        """After the loop: the collector unfrozen, back on as before, and a full collection now."""
        if self.gc_frozen:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            gc.collect()
            self.gc_frozen = False


# --------------------------------------------------------------------------------------- helpers
def parse_cpu_list(text: str | None) -> list[int] | None:
    """'2', '2,3', '0-1,4' -> sorted CPU numbers; None or '' -> None (no affinity asked for)."""
    if text is None or not str(text).strip():
        return None
    cpus: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"CPU range {part!r} runs backwards")
            cpus.update(range(lo, hi + 1))
        else:
            cpus.add(int(part))
    if not cpus or min(cpus) < 0:
        raise ValueError(f"not a CPU list: {text!r} (e.g. 2 or 2,3 or 0-1)")
    return sorted(cpus)


def parse_priority(text: str | int) -> int:
    """A SCHED_FIFO priority 1..99 (argparse `type=`: a bad value is a usage error, not a traceback)."""
    value = int(text)
    if not 1 <= value <= 99:
        raise ValueError(f"SCHED_FIFO priority {value} outside 1..99")
    return value


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _capabilities() -> int | None:
    """The effective capability set of this process (from /proc/self/status), or None."""
    status = _read("/proc/self/status")
    if status is None:
        return None
    for line in status.splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return None


def has_capability(cap: int) -> bool | None:
    caps = _capabilities()
    return None if caps is None else bool(caps >> cap & 1)


def _rlimit(name: str) -> tuple[int, int] | None:
    try:
        import resource
    except ImportError:
        return None
    res = getattr(resource, name, None)
    return None if res is None else resource.getrlimit(res)


def _fmt_limit(v: int) -> str:
    try:
        import resource
        if v == resource.RLIM_INFINITY:
            return "unlimited"
    except ImportError:
        pass
    return str(v)


def _fmt_bytes(v: int) -> str:
    s = _fmt_limit(v)
    return s if s == "unlimited" else f"{v / 2**20:g} MiB"


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else ctypes.CDLL(None, use_errno=True)


# --------------------------------------------------------------------------------------- apply
def apply_realtime(priority: int | None = None, cpus: list[int] | None = None, lock_memory: bool = False,
                   freeze_gc: bool = False) -> RealtimeReport:
    """Apply what is asked for to the calling thread / this process; see the module docstring.

    Never raises for a refusal (EPERM, ENOMEM, an unsupported platform): the report says what was
    applied and, in one line each, what was not and what would permit it."""
    report = RealtimeReport()
    if cpus is not None:
        _apply_affinity(report, list(cpus))
    if priority is not None:
        _apply_priority(report, int(priority))
    if lock_memory:
        _apply_mlockall(report)
    if freeze_gc:
        _apply_gc_freeze(report)
    return report


PR_SET_TIMERSLACK = 29


def minimal_timer_slack() -> bool:
    """The calling thread's timer slack down to 1 ns (prctl PR_SET_TIMERSLACK): a SCHED_OTHER thread's
    sleeps and select() timeouts otherwise end up to 50 us late, which a 1 kHz loop sees as jitter.
    False where it cannot be set (not Linux). Needs no privilege."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _apply_affinity(report: RealtimeReport, cpus: list[int]) -> None:
    if not cpus:
        raise ValueError("an empty CPU list")
    if not hasattr(os, "sched_setaffinity"):
        report.refused.append(f"CPU affinity {cpus}: not supported on {sys.platform}")
        return
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        allowed = sorted(os.sched_getaffinity(0))
        why = ("a CPU outside this process's cpuset (cgroup) or not online" if exc.errno == _errno.EINVAL
               else os.strerror(exc.errno or 0))
        report.refused.append(f"CPU affinity {cpus} refused ({_errno.errorcode.get(exc.errno, exc.errno)}: "
                              f"{why}); allowed CPUs: {allowed}")
        return
    got = sorted(os.sched_getaffinity(0))
    report.cpus = got
    if got == sorted(set(cpus)):
        report.applied.append(f"loop thread pinned to CPU {','.join(map(str, got))}")
    else:
        report.refused.append(f"CPU affinity {cpus} asked, {got} in force")


def _apply_priority(report: RealtimeReport, priority: int) -> None:
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        report.refused.append(f"SCHED_FIFO priority {priority}: not supported on {sys.platform}")
        return
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ValueError(f"SCHED_FIFO priority {priority} outside {lo}..{hi}")
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except OSError as exc:
        code = _errno.errorcode.get(exc.errno, str(exc.errno))
        rt = _rlimit("RLIMIT_RTPRIO")
        limit = f"RLIMIT_RTPRIO {_fmt_limit(rt[0])}/{_fmt_limit(rt[1])} (soft/hard)" if rt else "RLIMIT_RTPRIO unknown"
        cap = has_capability(CAP_SYS_NICE)
        hint = (f"needs CAP_SYS_NICE (have: {'yes' if cap else 'no' if cap is not None else '?'}) or "
                f"RLIMIT_RTPRIO >= {priority} ({limit}): LimitRTPRIO={priority} or AmbientCapabilities="
                "CAP_SYS_NICE in the systemd unit, or '@canbus - rtprio 90' in /etc/security/limits.d/")
        if cap:
            hint = ("CAP_SYS_NICE is there, so the RT budget is: a cgroup without cpu.rt_runtime_us "
                    "(containers) or kernel.sched_rt_runtime_us = 0")
        report.refused.append(f"SCHED_FIFO priority {priority} refused ({code}): {hint}; the loop runs SCHED_OTHER")
        return
    got_policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    got_priority = os.sched_getparam(0).sched_priority
    if got_policy == os.SCHED_FIFO and got_priority == priority:
        report.priority = got_priority
        report.applied.append(f"SCHED_FIFO priority {priority} on the loop thread (reset on fork: "
                              "later threads and children run SCHED_OTHER)")
    else:
        report.refused.append(f"SCHED_FIFO priority {priority} asked, policy {got_policy} priority {got_priority} in force")


def _mcl_flags() -> int:
    cur, fut = _MCL.get(platform.machine().lower(), _MCL["default"])
    return cur | fut


def _apply_mlockall(report: RealtimeReport) -> None:
    if not sys.platform.startswith("linux"):
        report.refused.append(f"mlockall: not supported here ({sys.platform})")
        return
    limit = _rlimit("RLIMIT_MEMLOCK")
    cap = has_capability(CAP_IPC_LOCK)
    try:
        import resource
        infinite = limit is not None and limit[0] == resource.RLIM_INFINITY
    except ImportError:
        infinite = False
    if not cap and not infinite:
        soft = _fmt_bytes(limit[0]) if limit else "unknown"
        report.refused.append(f"mlockall refused up front: RLIMIT_MEMLOCK is {soft} and no CAP_IPC_LOCK; with "
                              "MCL_FUTURE every allocation past that limit would fail. LimitMEMLOCK=infinity or "
                              "AmbientCapabilities=CAP_IPC_LOCK in the systemd unit, or '@canbus - memlock "
                              "unlimited' in /etc/security/limits.d/")
        return
    try:
        libc = _libc()
        rc = libc.mlockall(ctypes.c_int(_mcl_flags()))
        err = ctypes.get_errno()
    except (OSError, AttributeError) as exc:
        report.refused.append(f"mlockall: no libc mlockall ({exc})")
        return
    if rc != 0:
        code = _errno.errorcode.get(err, str(err))
        why = {"EPERM": "needs CAP_IPC_LOCK", "ENOMEM": "more memory mapped than RLIMIT_MEMLOCK or RAM allows",
               "EAGAIN": "some memory could not be locked"}.get(code, os.strerror(err))
        report.refused.append(f"mlockall(MCL_CURRENT|MCL_FUTURE) refused ({code}: {why})")
        return
    report.memory_locked = True
    locked = _vm_locked_kib()
    report.applied.append("memory locked (mlockall MCL_CURRENT|MCL_FUTURE)"
                          + (f": {locked / 1024:.0f} MiB resident and locked" if locked is not None else ""))


def _vm_locked_kib() -> int | None:
    status = _read("/proc/self/status")
    if status is None:
        return None
    for line in status.splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return None


def munlockall() -> bool:
    """Undo mlockall (tests); True on success."""
    try:
        return _libc().munlockall() == 0
    except (OSError, AttributeError):
        return False


def _apply_gc_freeze(report: RealtimeReport) -> None:
    report._gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    report.gc_frozen = True
    report.applied.append(f"garbage collector frozen ({gc.get_freeze_count()} objects) and disabled in the loop; "
                          "collected before it and after it")


# --------------------------------------------------------------------------------------- checks
def realtime_checks() -> list[str]:
    """One line per fact that matters for the loop's timing on this machine, each starting with
    [ok], [warn] or [info]. Reads only; changes nothing."""
    out: list[str] = []
    if not sys.platform.startswith("linux"):
        return [f"[warn] {sys.platform}: the real-time set-up (SCHED_FIFO, affinity, mlockall) is Linux only"]

    # kernel preemption model
    version = platform.version()
    rt_flag = _read("/sys/kernel/realtime")
    if rt_flag == "1" or "PREEMPT_RT" in version:
        out.append(f"[ok] kernel {platform.release()}: PREEMPT_RT")
    else:
        model = "PREEMPT_DYNAMIC" if "PREEMPT_DYNAMIC" in version else ("PREEMPT" if "PREEMPT" in version else "no preemption flag")
        preempt = _read("/sys/kernel/debug/sched/preempt")
        out.append(f"[info] kernel {platform.release()} ({model}{', ' + preempt if preempt else ''}): not PREEMPT_RT; "
                   "fine for 1 kHz with SCHED_FIFO on an isolated CPU, PREEMPT_RT bounds the worst case further")

    euid = os.geteuid()
    caps = _capabilities()
    if caps is not None:
        have = [n for n, b in (("CAP_SYS_NICE", CAP_SYS_NICE), ("CAP_IPC_LOCK", CAP_IPC_LOCK),
                               ("CAP_NET_ADMIN", CAP_NET_ADMIN)) if caps >> b & 1]
        out.append(f"[info] uid {euid}, effective capabilities: {', '.join(have) if have else 'none of CAP_SYS_NICE, CAP_IPC_LOCK, CAP_NET_ADMIN'}")

    rt = _rlimit("RLIMIT_RTPRIO")
    if rt is not None:
        nice_cap = caps is not None and bool(caps >> CAP_SYS_NICE & 1)
        ok = nice_cap or rt[0] > 0
        out.append(f"[{'ok' if ok else 'warn'}] RLIMIT_RTPRIO {_fmt_limit(rt[0])} (hard {_fmt_limit(rt[1])})"
                   + (": SCHED_FIFO allowed through CAP_SYS_NICE" if nice_cap else
                      "" if rt[0] > 0 else ": SCHED_FIFO will be refused (LimitRTPRIO= or limits.d rtprio)"))
    ml = _rlimit("RLIMIT_MEMLOCK")
    if ml is not None:
        lock_cap = caps is not None and bool(caps >> CAP_IPC_LOCK & 1)
        try:
            import resource
            inf = ml[0] == resource.RLIM_INFINITY
        except ImportError:
            inf = False
        ok = lock_cap or inf
        out.append(f"[{'ok' if ok else 'warn'}] RLIMIT_MEMLOCK {_fmt_bytes(ml[0])} (hard {_fmt_bytes(ml[1])})"
                   + (": mlockall allowed through CAP_IPC_LOCK" if lock_cap else
                      "" if inf else ": --mlockall will be refused (LimitMEMLOCK=infinity)"))

    runtime = _read("/proc/sys/kernel/sched_rt_runtime_us")
    period = _read("/proc/sys/kernel/sched_rt_period_us")
    if runtime is not None:
        r, per = int(runtime), int(period or 1_000_000)
        if r < 0 or r >= per:
            # throttling off: the safety net docs/hardware.md says to keep
            out.append(f"[warn] kernel.sched_rt_runtime_us = {r}"
                       + ("" if r < 0 else f" of {per}") + ": no RT throttling, a runaway RT loop can hang its "
                       "CPU and the machine with it; keep the safety net: sysctl kernel.sched_rt_runtime_us=950000")
        else:
            out.append(f"[ok] kernel.sched_rt_runtime_us = {r} of {per}: RT tasks get at most {100.0 * r / per:.0f} "
                       "% of each period, the rest stays for the kernel and the shell (leave it)")

    cmdline = _read("/proc/cmdline") or ""
    params = {p.split("=", 1)[0]: (p.split("=", 1)[1] if "=" in p else "") for p in cmdline.split() if p}
    iso = {k: params[k] for k in ("isolcpus", "nohz_full", "rcu_nocbs", "irqaffinity") if k in params}
    if iso:
        out.append("[ok] CPU isolation on the kernel command line: " + " ".join(f"{k}={v}" for k, v in iso.items())
                   + " (pin the loop there with --cpu)")
    else:
        out.append(f"[info] no isolcpus/nohz_full on the kernel command line ({os.cpu_count()} CPUs): the loop "
                   "shares its CPU with everything else; isolcpus=N nohz_full=N rcu_nocbs=N keeps one for it")
    try:
        allowed = sorted(os.sched_getaffinity(0))
        out.append(f"[info] this process may run on CPUs {','.join(map(str, allowed))}; policy "
                   f"{_policy_name(os.sched_getscheduler(0))}, priority {os.sched_getparam(0).sched_priority}")
    except (AttributeError, OSError):
        pass

    governors = {}
    for path in sorted(glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_governor")):
        g = _read(path)
        if g:
            governors.setdefault(g, []).append(path.split("/")[5][3:])
    if governors:
        bad = {g: c for g, c in governors.items() if g != "performance"}
        text = "; ".join(f"{g} on CPU {','.join(c)}" for g, c in governors.items())
        out.append(f"[{'warn' if bad else 'ok'}] CPU frequency governor: {text}"
                   + (" (performance keeps the clock up: `cpupower frequency-set -g performance`)" if bad else ""))
    else:
        out.append("[info] CPU frequency governor not readable (no cpufreq: a VM, or fixed clock)")

    slack = _read("/proc/self/timerslack_ns")
    if slack is not None:
        out.append(f"[info] timer slack {int(slack) / 1000:g} us (SCHED_OTHER sleeps may end this late; "
                   "SCHED_FIFO threads have none)")
    if Path("/.dockerenv").exists() or "container" in os.environ:
        out.append("[warn] in a container: SCHED_FIFO needs an RT budget for its cgroup and CAP_SYS_NICE")
    return out


def _policy_name(policy: int) -> str:
    policy &= ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == policy:
            return name
    return str(policy)


def add_realtime_args(p) -> None:
    """The real-time flags of a node command (argparse): --rt-priority, --cpu, --mlockall, --gc-freeze."""
    p.add_argument("--rt-priority", type=parse_priority, metavar="N",
                   help="SCHED_FIFO priority 1-99 for the loop thread (needs CAP_SYS_NICE or RLIMIT_RTPRIO >= N; "
                        "where refused: a warning, and the loop runs SCHED_OTHER)")
    p.add_argument("--cpu", type=parse_cpu_list, metavar="LIST",
                   help="pin the loop thread to these CPUs: 3, 2,3 or 2-3 (ideally isolated: isolcpus=)")
    p.add_argument("--mlockall", action="store_true",
                   help="lock the process's memory (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK unlimited)")
    p.add_argument("--gc-freeze", action="store_true",
                   help="freeze and disable the garbage collector for the loop (it collects before and after)")


def main(argv: list[str] | None = None) -> int:
    """`python -m exhil_lib.rt`: print the checks (and, with arguments, what applying would do)."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m exhil_lib.rt", description="real-time checks of this machine")
    add_realtime_args(p)
    args = p.parse_args(argv)
    for line in realtime_checks():
        print(line)
    if args.rt_priority is not None or args.cpu or args.mlockall or args.gc_freeze:
        report = apply_realtime(args.rt_priority, args.cpu, args.mlockall, args.gc_freeze)
        for line in report.lines():
            print(line)
        report.restore()
        return 0 if report.ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
