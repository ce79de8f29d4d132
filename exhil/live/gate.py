"""Whether a machine's profile allows the bench panel (`exhil panel`): its `[live] panel = true`.

The bench profiles (bench, and realistic, which extends it) set it; a machine profile leaves it out
(foreign-j1939, canopen, a user's new one), and the panel then refuses that machine: its buttons are a
bench convenience, not a safety function (docs/live-views.md). The run says what its profile allows in
every node's `info` (`run.live_panel`), which the panel reads before it serves a page.
"""

from __future__ import annotations


def panel_allowed(profile) -> bool:
    live = (getattr(profile, "extra", None) or {}).get("live") or {}
    return live.get("panel") is True
