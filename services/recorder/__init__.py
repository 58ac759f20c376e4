"""The recorder: every message of a robot to MCAP (and optionally rerun), the report and the replay.

- `mcap_writer`: `McapRecorder` (one JSON Schema per type, one channel per key,
  chunked, zstd, flushed often enough that a SIGKILL loses at most the last
  flush interval) and `read_mcap` / `mcap_counts`, which also read a file cut
  off by SIGKILL.
- `rerun_log`: decoded messages -> rerun entities that mirror the key
  expressions, on the run's clock, with a blueprint.
- `node`: the recorder service (`python -m services.recorder.node`).
- `report`: paper-style figures (Figs. 14–21) and `index.md` from an MCAP file alone.
- `replay`: republish a recording on the bus, paced by its log times.
"""
