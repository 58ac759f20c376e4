"""The shadow twin: the robot predicted with eq. (1) beside it, its residual, and the load it learns."""
