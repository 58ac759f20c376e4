"""The runtime every node uses: the zenoh bus, typed config and CLI flags, errors, process launch,
the lockstep helpers and the router. Imports nothing here, so `import services.runtime.x` stays cheap."""
