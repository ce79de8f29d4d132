"""No garbage in the loop (issue 10): the three nodes' ticks retain no memory and make no cyclic garbage.

The loop runs with the collector frozen out (exhil_lib/node_runtime.py `frozen_heap`): reference counting
frees what a tick allocates at once, unless a tick keeps something (a list that grows, a cache that
fills) or builds reference cycles, which only a collection would free. Both would grow the process
without bound on a machine that runs for hours. tracemalloc counts every block Python allocates.
"""

from __future__ import annotations

import gc
import tracemalloc

from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep

WARM_UP = 2_000          # ticks before the first count: the caches of the first ticks fill
TICKS = 10_000


def test_ten_thousand_ticks_retain_no_memory_and_make_no_cyclic_garbage():
    marks = {}

    def on_tick(t, plant, ecu, gateway):
        k = gateway.stats.ticks
        if k == WARM_UP:
            marks["start"] = tracemalloc.get_traced_memory()[0]
            marks["gc_before"] = gc.get_count()
        elif k == WARM_UP + TICKS:
            marks["end"] = tracemalloc.get_traced_memory()[0]
            marks["cycles"] = gc.collect()      # the collector is off in the loop: what would it find?

    tracemalloc.start()
    try:
        cfg = RunConfig()
        gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), on_tick=on_tick,
                                            max_time=(WARM_UP + TICKS + 10) * 0.001)
    finally:
        tracemalloc.stop()
    assert gateway.stats.ticks > WARM_UP + TICKS and gateway.sequencer.phase == "cycle"
    grown = marks["end"] - marks["start"]
    # a few hundred bytes of noise (a float cached here or there); a leak of one object a tick is 10 000+
    assert grown < 8 * 1024, f"the loop retained {grown} bytes over {TICKS} ticks"
    assert marks["cycles"] < 100, f"{marks['cycles']} objects in reference cycles after {TICKS} ticks"
