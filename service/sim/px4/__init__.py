"""The pure core of the simulated PX4 vehicle: modes, kinematics, parameters, missions, logic.

Nothing here opens a socket, reads a clock or logs; `service.sim.vehicle` is the I/O shell.
"""
