"""In-process simulators above the cores: the fixed-path batch run, the world run, sweeps over many
scenarios, and the run metrics the distributed summary shares. No zenoh: the same cores, stepped in a loop."""
