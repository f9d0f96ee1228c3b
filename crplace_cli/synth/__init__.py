"""A synthetic city in the exact nuScenes on-disk format (`crplace synth`).

Modules, each a set of plain numpy functions:

- `world`   : the city (street grid, buildings, landmarks, furniture), parked cars per run, traffic;
- `routes`  : logs, scenes and ego trajectories (2 Hz key frames, > 105 days, rain / night);
- `sensors` : the nuScenes-like rig and the LiDAR / radar simulation;
- `render`  : 2.5-D column ray casting of the six cameras;
- `generate`: drives `NuScenesWriter` (presets tiny / demo / large).
"""
