"""Calibration of a rig: encoder zero offsets and the identified nominal model.

`sdc-hil calibrate zero` reads the encoders at rest; `sdc-hil calibrate identify` runs an
excitation inside the limits and fits J_m, I_m, K_m and friction by least squares. Both write
one calibration file (file.py) that the controller then uses as its nominal model.
"""
