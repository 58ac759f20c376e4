"""The motor bridge: ODrive axes over CAN (CANSimple) behind the plant contract (core: pure; node: the service)."""
