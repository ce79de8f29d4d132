"""The plant kernel against another revision's: the same periods through this tree's `hydraulics.advance` and a
git revision's, in compiled loops, interleaved, medians of CPU time per 1 ms period, and whether both end in the
same state to the bit.

    python -m exhil.benchmarks.plant_kernel [--against HEAD] [--repeats 7] [--json F]

The periods are S1's (FO-ASTSMC, the bus-free closed loop, each machine at its own integration): every valve
command and rod load the plant received, replayed open loop on the paper's machine (profile bench) and on the
realistic one. The other revision's plant_server/hydraulics.py is taken with `git show` and compiled beside
this one (a few seconds); it must have the same state and parameter layout. A compiled loop calls the kernel
once a period, as the bus-free simulation does, so no Python is timed. The host's speed drifts: read the
ratio, measured in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from plant_server import hydraulics as hy

MACHINES = (("bench", None), ("realistic", "realistic"))


def _fail(message: str):
    print(f"exhil.benchmarks.plant_kernel: {message}", file=sys.stderr)
    raise SystemExit(2)


@njit(nogil=True)
def _replay(advance, z, cyl, par, g, applied, previous, n_prev, loads, nsub, h, out):
    for k in range(applied.shape[0]):
        advance(z, cyl, par, g, applied[k], previous[k], n_prev, loads[k], nsub, h, out)


def revision_kernels(rev: str, folder: Path):
    """plant_server/hydraulics.py of git revision `rev`, imported as a module of its own."""
    root = Path(hy.__file__).resolve().parents[1]
    try:
        text = subprocess.run(["git", "show", f"{rev}:plant_server/hydraulics.py"], cwd=root, check=True,
                              capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        _fail(f"cannot read plant_server/hydraulics.py at {rev!r}: {(getattr(e, 'stderr', '') or str(e)).strip()}")
    path = folder / "hydraulics_against.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("hydraulics_against", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    if (mod.NZ, mod.N_P, mod.N_OUT) != (hy.NZ, hy.N_P, hy.N_OUT):
        _fail(f"{rev}'s kernel has another state or parameter layout: not comparable")
    return mod


def s1_periods(label: str, profile):
    """The plant, and the arguments of each period's `advance` call, over S1 (as `step` passes them)."""
    from exhil.studies.plant_accuracy import record
    from plant_server.model import ExcavatorPlant

    hist = record(label, profile, "s1")
    plant = ExcavatorPlant(hist.machine)
    plant.reset(hist.start, hist.start_forces)
    plant._set_dt(hist.dt)
    cmd = np.ascontiguousarray(hist.commands, dtype=np.float64)
    n, m = len(cmd), plant._delay_periods
    if plant.machine.valves.delay > 0.0:      # the valve drivers' delay line, as plant_kernel_step keeps it
        applied = np.concatenate([np.zeros((m, 3)), cmd[:n - m]])
        previous = np.concatenate([np.zeros((m + 1, 3)), cmd[:n - m - 1]])
        n_prev = plant._delay_substeps
    else:
        applied, previous, n_prev = cmd, cmd, 0
    return plant, applied, previous, n_prev, np.ascontiguousarray(hist.forces, dtype=np.float64)


def measure(against: str = "HEAD", repeats: int = 7, progress=print) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        other = revision_kernels(against, Path(tmp))
        kernels = (("this tree", hy.advance), (against, other.advance))
        cases = []
        for label, profile in MACHINES:
            progress(f"  recording S1 on {label} ...")
            cases.append((label, *s1_periods(label, profile)))
        samples = {}
        states = {}
        for rep in range(repeats + 1):             # the first round compiles and warms: not counted
            for label, plant, applied, previous, n_prev, loads in cases:
                for name, advance in kernels:
                    z, par, out = plant._z.copy(), plant._par.copy(), plant._out.copy()
                    t0 = time.process_time()
                    _replay(advance, z, plant._cyl, par, plant._g, applied, previous, n_prev, loads, plant._nsub,
                            plant._h, out)
                    cpu = time.process_time() - t0
                    if rep:
                        samples.setdefault((label, name), []).append(cpu / len(applied) * 1e6)
                    states[label, name] = z
        rows = []
        for label, plant, applied, *_ in cases:
            this = statistics.median(samples[label, "this tree"])
            them = statistics.median(samples[label, against])
            rows.append({"machine": label, "substeps": plant._nsub, "scheme": plant.machine.integration.scheme,
                         "periods": len(applied), "us_per_period": this, "against_us_per_period": them,
                         "cheaper_x": them / this,
                         "same_state": bool(np.array_equal(states[label, "this tree"], states[label, against])),
                         "samples_us": samples[label, "this tree"], "against_samples_us": samples[label, against]})
    return {"against": against, "repeats": repeats, "rows": rows}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD", help="the git revision to compare with (default HEAD)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", help="write the figures as JSON")
    a = ap.parse_args(argv)
    r = measure(a.against, a.repeats)
    print(f"hydraulics.advance over S1, CPU us per 1 ms period (medians of {a.repeats}, interleaved):")
    for row in r["rows"]:
        print(f"  {row['machine']:9s} {row['scheme']} {row['substeps']:2d} substeps: this tree "
              f"{row['us_per_period']:6.2f}, {a.against} {row['against_us_per_period']:6.2f}: "
              f"x{row['cheaper_x']:.3f} cheaper; the same final state to the bit: "
              f"{'yes' if row['same_state'] else 'NO'}")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1) + "\n")


if __name__ == "__main__":
    main()
