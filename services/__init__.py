"""The cushion robot's services and the layers they stand on.

Lowest first; a module imports only from its own layer and the ones below (`tests/unit/test_layering.py`):

- `services.common`: the shared contracts, numpy only (robot model, limits, reference and gain types,
  the paper's paths, the plant gate, the service registry);
- `services.vision`: camera geometry shared by the roof-camera renderer and the real localiser (OpenCV);
- `services.runtime`: bus, config, errors, launch, lockstep, router (zenoh);
- one sub-package per service: a pure `core` and a thin `node`;
- `services.sim`: the in-process simulators, sweeps and evaluation metrics, above the cores;
- `services.run`: `cushion run`, the stack of a run built from `deploy/stacks/`.
"""
