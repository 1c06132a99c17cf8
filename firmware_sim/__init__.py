"""Drive and plant emulator: the rig side of sdc-hil (true dynamics, encoders, drive firmware)."""
