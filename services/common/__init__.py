"""Shared contracts: what every service, the twin and the simulators agree on. numpy only.

No zenoh, cvxpy, cv2 or rerun, and nothing from `twin/` or from a service, so a robot install,
the twin and the in-process simulators import the same definitions.
"""
