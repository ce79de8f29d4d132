"""Read-only names exhil/run.py still reads on the gateway node (issue 23, branch h23g): the machine
adapter by its old name, and three of the sequencer's. exhil/run.py is rewritten against
`GatewayNode.adapter` and `status()` beside this branch; the lead removes this module at the merge."""

from __future__ import annotations


class RunAliases:
    @property
    def canopen(self):
        return self.adapter if self.adapter.name == "canopen" else None

    phase = property(lambda self: self.sequencer.phase)
    cycle_done = property(lambda self: self.sequencer.cycle_done)
    cycle_aborted = property(lambda self: self.sequencer.cycle_aborted)
