"""State estimator (issue 6 part 3): a Kalman filter that fuses delayed camera poses with the plant model.

`core` is pure (numpy only, no bus): the filter, its latency-compensation buffer, gating and the
degraded flag. A node that moves `sense/pose` and `cmd/wheels` through it is still to be written.
"""
