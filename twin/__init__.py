"""The plant twin and what only a simulator has.

- the plant: physics of eq. (1) behind the shared plant gate (`plant.py`) and its node (`node.py`);
- worlds: rooms, obstacles and scenarios (`world.py`, `scenario.py`, `rooms.py`, `catalog.py`);
- synthetic sensors: ultrasonic ray casts (`ultrasonic.py`, `sensor.py`), the roof camera's renderer
  and board images (`camera.py`, `boards.py`) and the camera node (`camera_node.py`).

Imports the shared layers (`services.common`, `services.vision`, `services.runtime`), never a service.
"""
