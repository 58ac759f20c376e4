"""The live safety monitor (docs/safety.md): |θ̇| ≤ a, collisions, stale or lost critical services.

`core` is pure (no zenoh): sources and small rules, nav2-collision-monitor
style, the most severe action wins. `node` moves messages between the bus
and the core; `estop_cli` is `cushion estop`.
"""
