"""The robot's limits and fixed dimensions, each defined once (the paper's Table I and Sec. II).

Every service, simulator and tool reads these; a parameter file may override a service's
copy (e.g. the monitor's `a`), never the definition.
"""

from __future__ import annotations

import math

#: a: the safe angular velocity |θ̇| ≤ a that the user must never exceed (rad/s), π/6 in the paper.
A_SAFE = math.pi / 6
#: Table I: the robot's linear speed limit (m/s).
V_MAX = 0.6
#: "At rest" for arrival: linear speed below this (m/s).
REST_SPEED = 0.05
#: Height of the ArUco marker on top of the robot above the floor (m), what the roof camera sees.
MARKER_HEIGHT = 0.60
#: "At rest" for turning: |θ̇| below this (rad/s), about a tenth of a (a plant handover needs both, at rest).
REST_RATE = 0.05
