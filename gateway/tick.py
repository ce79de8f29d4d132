"""The gateway's update as one compiled call: supervise, the drive's decision, the law, the command.

    driving = gateway_update(law_update, law_reset, sup, drive, law_state, feedback, t, positions,
                             position_time, tick_positions, ecu_age, ecu_enabled, estop, overruns)

is, in one call, what `GatewayParts.update` (gateway/assembly.py) does through the parts' methods: the
supervisor's checks (gateway/supervisor.py `supervisor_evaluate`), the positions of the tick copied, the
drive's decision (gateway/drive.py `drive_begin`), the law reset when driving begins and updated with the
drive's error (its `kernel_reset` / `kernel_update`), then `drive_finish`. The same kernels in the same
order: the figures are the Python path's to the bit. A non-finite command leaves DI_NONFINITE set for the
caller (the node raises it from Python, with its text; the simulation in its loop).

The node calls `update_for(law)`: a shipped law's own cached function (numba cannot cache one that takes
another compiled function as an argument, so each shipped law gets one with its kernels compiled in), None
for any other law (the node keeps the parts' methods: a plug-in law's kernels are not compiled per process
on the node's start). The bus-free simulation inlines `gateway_update` into its loop (exhil/running/sim_loop.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

from numba import njit

from exhil_lib.jit_cache import forget_stale_caches
from gateway.controllers.afsmc import afsmc_reset, afsmc_update
from gateway.controllers.fo_astsmc import fo_astsmc_reset, fo_astsmc_update
from gateway.controllers.pid import pid_reset, pid_update
from gateway.controllers.tsmc import tsmc_reset, tsmc_update
from gateway.drive import drive_begin, drive_finish
from gateway.drive_state import DV_COMMAND, DV_ERROR
from gateway.supervisor import supervisor_enabled, supervisor_evaluate, supervisor_fault_code, supervisor_may_move

# numba keys each cache on its own file: this one inlines every kernel of the gateway's package
_GATEWAY = Path(__file__).parent
forget_stale_caches(__file__, *[str(p) for p in (*_GATEWAY.glob("*.py"), *(_GATEWAY / "controllers").glob("*.py"))])

DS_VECTORS = 2      # the drive chain's rows of 3 (gateway/drive_state.py)


@njit(nogil=True, inline="always")
def gateway_update(law_update, law_reset, sup, drive, law_state, feedback, t, positions, position_time,
                   tick_positions, ecu_age, ecu_enabled, estop, overruns) -> bool:
    """Gateway tick at `t` from the measured `positions` (and when each arrived): True if the valves follow
    the drive's command (drive_state DV_COMMAND) this tick; the law's output into `feedback`."""
    dv = drive[DS_VECTORS]
    supervisor_evaluate(sup, t, positions, position_time, ecu_age, ecu_enabled, estop, dv[DV_COMMAND], overruns)
    for i in range(3):
        tick_positions[i] = positions[i]
    action = drive_begin(drive, t, supervisor_may_move(sup), supervisor_fault_code(sup), supervisor_enabled(sup),
                         tick_positions)
    if action == 0:
        return False
    error = dv[DV_ERROR]
    if action == 1:
        law_reset(law_state, error)
    law_update(law_state, error, feedback)
    return drive_finish(drive, feedback)


@njit(cache=True, nogil=True)
def _update_fo_astsmc(sup, drive, law_state, feedback, t, positions, position_time, tick_positions, ecu_age,
                      ecu_enabled, estop, overruns):
    return gateway_update(fo_astsmc_update, fo_astsmc_reset, sup, drive, law_state, feedback, t, positions,
                          position_time, tick_positions, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_pid(sup, drive, law_state, feedback, t, positions, position_time, tick_positions, ecu_age,
                ecu_enabled, estop, overruns):
    return gateway_update(pid_update, pid_reset, sup, drive, law_state, feedback, t, positions, position_time,
                          tick_positions, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_tsmc(sup, drive, law_state, feedback, t, positions, position_time, tick_positions, ecu_age,
                 ecu_enabled, estop, overruns):
    return gateway_update(tsmc_update, tsmc_reset, sup, drive, law_state, feedback, t, positions, position_time,
                          tick_positions, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_afsmc(sup, drive, law_state, feedback, t, positions, position_time, tick_positions, ecu_age,
                  ecu_enabled, estop, overruns):
    return gateway_update(afsmc_update, afsmc_reset, sup, drive, law_state, feedback, t, positions,
                          position_time, tick_positions, ecu_age, ecu_enabled, estop, overruns)


# each shipped law's fused update, by its kernels
_SHIPPED = {(fo_astsmc_update, fo_astsmc_reset): _update_fo_astsmc, (pid_update, pid_reset): _update_pid,
            (tsmc_update, tsmc_reset): _update_tsmc, (afsmc_update, afsmc_reset): _update_afsmc}


def update_for(law):
    """The fused update compiled for `law`'s kernels (a shipped law), or None (a law of another package)."""
    cls = type(law)
    fused = _SHIPPED.get((cls.kernel_update, cls.kernel_reset))
    if fused is None:
        return None
    owner = next(c for c in cls.__mro__ if "kernel_update" in vars(c))
    if cls.update is not owner.update or cls.reset is not owner.reset:
        return None                       # a subclass with an update of its own: its Python methods
    return fused


def kernel_modules() -> list[str]:
    """The files whose kernels `gateway_update` inlines (for a loop that inlines it in turn)."""
    return [sys.modules[__name__].__file__, *[str(p) for p in (*_GATEWAY.glob("*.py"),
                                                                *(_GATEWAY / "controllers").glob("*.py"))]]
