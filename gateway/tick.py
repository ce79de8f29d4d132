"""The gateway's update as one compiled call: supervise, the drive's decision, the law, the command.

    driving = gateway_update(law_update, law_reset, sup, drive, law_state, feedback, t, positions,
                             position_time, tick_positions, ecu_age, ecu_enabled, estop, overruns)

is, in one call, what `GatewayParts.update` (gateway/assembly.py) does through the parts' methods: the
supervisor's checks (gateway/supervisor.py `supervisor_evaluate`), the positions of the tick copied, the
drive's decision (gateway/drive.py `drive_begin`), the law reset when driving begins and updated with the
drive's error (its `kernel_reset` / `kernel_update`), then `drive_finish`. The same kernels in the same
order: the figures are the Python path's to the bit. A non-finite command leaves DI_NONFINITE set for the
caller (the node raises it from Python, with its text; the simulation in its loop).

The node calls `update_for(law)`: a shipped law's own cached function over one table of the arrays'
addresses (below; numba cannot cache a function that takes another compiled function as an argument, so
each shipped law gets one with its kernels compiled in), None for any other law (the node keeps the parts'
methods: a plug-in law's kernels are not compiled per process on the node's start). The bus-free
simulation inlines `gateway_update` into its loop (exhil/running/sim_loop.py).
"""

from __future__ import annotations

from pathlib import Path

from numba import njit

import exhil_lib.array_table
from exhil_lib.array_table import view_F, view_f, view_i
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
forget_stale_caches(__file__, exhil_lib.array_table.__file__, *[str(p) for p in (*_GATEWAY.glob("*.py"), *(_GATEWAY / "controllers").glob("*.py"))])

DS_VECTORS = 2      # the drive chain's rows of 3 (gateway/drive_state.py)


@njit(nogil=True, inline="always")
def gateway_decide(sup, drive, t, positions, position_time, tick_positions, ecu_age, ecu_enabled, estop,
                   overruns) -> int:
    """Gateway tick at `t` up to the law: the supervisor's checks, the tick's positions copied, the drive's
    decision: 0 neutral, 1 driving begins (the law is reset with the drive's error, drive_state DV_ERROR),
    2 driving continues. A loop that steps its law from Python calls this, then drive_finish."""
    supervisor_evaluate(sup, t, positions, position_time, ecu_age, ecu_enabled, estop, drive[DS_VECTORS][DV_COMMAND],
                        overruns)
    for i in range(3):
        tick_positions[i] = positions[i]
    return drive_begin(drive, t, supervisor_may_move(sup), supervisor_fault_code(sup), supervisor_enabled(sup),
                       tick_positions)


@njit(nogil=True, inline="always")
def gateway_update(law_update, law_reset, sup, drive, law_state, feedback, t, positions, position_time,
                   tick_positions, ecu_age, ecu_enabled, estop, overruns) -> bool:
    """Gateway tick at `t` from the measured `positions` (and when each arrived): True if the valves follow
    the drive's command (drive_state DV_COMMAND) this tick; the law's output into `feedback`."""
    action = gateway_decide(sup, drive, t, positions, position_time, tick_positions, ecu_age, ecu_enabled, estop,
                            overruns)
    if action == 0:
        return False
    error = drive[DS_VECTORS][DV_ERROR]
    if action == 1:
        law_reset(law_state, error)
    law_update(law_state, error, feedback)
    return drive_finish(drive, feedback)


# ---------------------------------------------------------------- the node's call, from one table of addresses
# The tick's 25 arrays cost more to unbox from Python than its work: the node passes one table of their
# addresses (exhil_lib/array_table.py), made once before the loop, and the kernel views the same memory;
# it ticks exactly as with the arrays (hil_tests/test_gateway_tick.py). The parts own the arrays and write
# them in place; the node checks that they still hold the same state tuples before each call, and makes a
# new table if not.

SUPERVISOR_LAYOUT, DRIVE_LAYOUT, IO_LAYOUT = "fFiF", "ifFFF", "ffff"    # io: feedback, positions, their times, the tick's


@njit(nogil=True, inline="always")
def _update_at(law_update, law_reset, table, law_state, t, ecu_age, ecu_enabled, estop, overruns):
    """gateway_update over the arrays of rows 0-12 of `table` (SUPERVISOR_LAYOUT, DRIVE_LAYOUT, IO_LAYOUT)."""
    sup = (view_f(table, 0), view_F(table, 1), view_i(table, 2), view_F(table, 3))
    drive = (view_i(table, 4), view_f(table, 5), view_F(table, 6), view_F(table, 7), view_F(table, 8))
    return gateway_update(law_update, law_reset, sup, drive, law_state, view_f(table, 9), t, view_f(table, 10),
                          view_f(table, 11), view_f(table, 12), ecu_age, ecu_enabled, estop, overruns)


# each shipped law: its layout (rows 13 on), and its update over the table, the law's state viewed as it is
FO_ASTSMC_LAYOUT, PID_LAYOUT, TSMC_LAYOUT, AFSMC_LAYOUT = "FFfFFifFfffF", "FFfFffF", "FFfFffF", "FFfFFFfF"


@njit(cache=True, nogil=True)
def _update_fo_astsmc(table, t, ecu_age, ecu_enabled, estop, overruns):
    law = (view_F(table, 13), view_F(table, 14), view_f(table, 15), view_F(table, 16), view_F(table, 17), view_i(table, 18),
           view_f(table, 19), view_F(table, 20), view_f(table, 21), view_f(table, 22), view_f(table, 23), view_F(table, 24))
    return _update_at(fo_astsmc_update, fo_astsmc_reset, table, law, t, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_pid(table, t, ecu_age, ecu_enabled, estop, overruns):
    law = (view_F(table, 13), view_F(table, 14), view_f(table, 15), view_F(table, 16), view_f(table, 17), view_f(table, 18), view_F(table, 19))
    return _update_at(pid_update, pid_reset, table, law, t, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_tsmc(table, t, ecu_age, ecu_enabled, estop, overruns):
    law = (view_F(table, 13), view_F(table, 14), view_f(table, 15), view_F(table, 16), view_f(table, 17), view_f(table, 18), view_F(table, 19))
    return _update_at(tsmc_update, tsmc_reset, table, law, t, ecu_age, ecu_enabled, estop, overruns)


@njit(cache=True, nogil=True)
def _update_afsmc(table, t, ecu_age, ecu_enabled, estop, overruns):
    law = (view_F(table, 13), view_F(table, 14), view_f(table, 15), view_F(table, 16), view_F(table, 17), view_F(table, 18),
           view_f(table, 19), view_F(table, 20))
    return _update_at(afsmc_update, afsmc_reset, table, law, t, ecu_age, ecu_enabled, estop, overruns)


# each shipped law's update over a table, and the layout of its state, by its kernels
_SHIPPED = {(fo_astsmc_update, fo_astsmc_reset): (_update_fo_astsmc, FO_ASTSMC_LAYOUT),
            (pid_update, pid_reset): (_update_pid, PID_LAYOUT),
            (tsmc_update, tsmc_reset): (_update_tsmc, TSMC_LAYOUT),
            (afsmc_update, afsmc_reset): (_update_afsmc, AFSMC_LAYOUT)}


def update_for(law):
    """(the update compiled for `law`'s kernels, over a table, the layout its state must have), or None: a
    law of another package, or a subclass with an update of its own (its Python methods are ticked)."""
    cls = type(law)
    shipped = _SHIPPED.get((cls.kernel_update, cls.kernel_reset))
    if shipped is None:
        return None
    owner = next(c for c in cls.__mro__ if "kernel_update" in vars(c))
    if cls.update is not owner.update or cls.reset is not owner.reset:
        return None
    return shipped

