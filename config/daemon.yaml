# The controller daemon on the rig PC: `sdc-hil run --config config/daemon.yaml`
# (tools/sdc-hil.service runs it as /etc/sdc-hil/daemon.yaml). Every key is optional except
# `scenario`; relative paths are taken from this file's directory. Flags of `sdc-hil run`
# override the keys (`sdc-hil run --help`).

scenario: table2_group1   # built-in name or file: controller settings, nominal model, limits
                          # (its controller.estimator: dob | kalman, docs/controller.md)
controller: sdc_mpc
start: disabled           # disabled: nothing moves until `sdc-hil enable`; scenario: follow it
# seconds: 600            # run time; left out: until `systemctl stop` (SIGTERM)
# calibration: /var/lib/sdc-hil/calibration.yaml   # from `sdc-hil calibrate identify`
# json: /var/lib/sdc-hil/last-run.json

bus:
  interface: socketcan
  channel: can0
  node_id: 1

loop:
  # period_s: 1.0e-3      # default: the scenario's ts
  # lockstep: false       # true: unpaced, for an emulator in lockstep on the bus
  watchdog_cycles: 10     # K cycles without valid feedback -> safe stop
  startup_timeout_s: 5.0
  stop_ramp_s: 0.2        # SIGTERM or `sdc-hil disable`: torque to zero over this
  record_s: 60.0          # the run summary covers the last this many seconds

realtime:
  fifo_priority: 80
  cpus: [1]
  mlockall: true
  freeze_gc: false        # true: no collection in the loop (setup is frozen out of it anyway)

socket:
  path: /run/sdc-hil/sdc-hil.sock
  mode: 0660
  group: sdc-hil          # members may command the joint (`usermod -aG sdc-hil NAME`)
  # mode open to other users (0666, 0604) and an owner other than the daemon's user are refused
  trajectory_dirs: [/var/lib/sdc-hil/trajectories]   # `reference file` reads only in these

limits:
  hard: {lower: -0.6, upper: 0.6}   # rad: the rig's end stops less a margin; soft limits
                                    # stay inside
  soft_file: /var/lib/sdc-hil/limits.yaml   # `sdc-hil limits set` writes it atomically
  output: link   # the angle the soft and hard limits bound (the default): link | motor | both

jog:
  speed: 0.2              # rad/s when `sdc-hil jog` gives none
  max_speed: 1.0

recording:
  # One directory per run: runs/<UTC start>-<pid>/ with capture.blf (every CAN frame),
  # capture.json (the sidecar `sdc-hil replay` reads), capture.cycles (the loop's references
  # and modes), run.rrd (Rerun) and summary.png; runs/latest links the newest. A restart never
  # truncates a run; one killed is labelled so in its capture.json at the next start.
  dir: /var/lib/sdc-hil/runs
  keep_runs: 50            # the oldest removed at a start (about 36 MB a minute of run at 1 kHz)
  # Or fixed paths (an old file is renamed aside with its time, not truncated):
  # rrd: /var/lib/sdc-hil/last-run.rrd
  # summary_png: /var/lib/sdc-hil/last-run.png
  # capture: /var/lib/sdc-hil/last-run.blf
