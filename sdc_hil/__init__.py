"""sdc-hil: SDC-MPC hardware-in-the-loop controller for flexible-joint rigs."""

__version__ = "0.1.0"
