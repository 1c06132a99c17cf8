"""Telemetry of the control loop: Rerun recordings (.rrd) written off the control path, and a
PNG summary of a run."""
