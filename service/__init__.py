"""sidestep: camera-based dynamic-obstacle avoidance for small drones."""

__version__ = "0.1.0"
