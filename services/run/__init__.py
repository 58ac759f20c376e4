"""`cushion run`: the distributed stack end to end, every service in its own process.

cli (arguments, checks, the run from start to summary), stack (the stack files of deploy/stacks/ and the
services they give for a run), supervise (watching the bus while the stack runs), summary (the run's
summary from what the bus carried), camera_fit (whether the roof camera sees the scenario, --camera-fit).
"""
