"""`cushion switch twin|robot`: hand the plant over between the twin and the robot at run time."""
