"""Formation companion: formation MPC, setpoint streaming over MAVLink, Zenoh between vehicles."""
__version__ = "0.1.0"
