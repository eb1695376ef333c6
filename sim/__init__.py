"""PX4-style multi-vehicle quadrotor SITL: thesis rigid-body physics, emulated inner loop, MAVLink."""
__version__ = "0.1.0"
