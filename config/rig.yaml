# The emulated rig (python -m firmware_sim --rig config/rig.yaml). Every key is optional;
# the values below are the defaults of firmware_sim.rig.RigConfig except where noted.
ts: 1.0e-3          # s, nominal sample time: one plant step per SYNC in lockstep
seed: 1             # encoder noise; fault injection uses a stream derived from it
node_id: 1          # CANopen node id, 1..127 (identifiers 0x180+n, 0x200+n, ...)

plant:              # the true rig, sdc_hil.schema.plant.PlantParams (a scenario's plant: too)
  J_m: 0.54e-3      # kg m^2
  I_m: 1.0e-3       # kg m^2
  K_m: 38.5         # N m/rad
  N_m: 1.0
  coulomb_motor: 0.01
  viscous_motor: 1.0e-3
  coulomb_link: 0.0
  viscous_link: 1.0e-3
  friction_smoothing: 1.0e-2
  substeps: 10
  end_stops: null            # [lower, upper] link angles, rad, of mechanical end stops (none here;
  end_stop_stiffness: 1.0e3  # `sdc-hil run --emulate` puts them 0.1 rad beyond the hard limits)
  end_stop_damping: 1.0      # N m/rad and N m s/rad: a contact that pushes, never pulls
  initial_state: [0.0, 0.0, 0.0, 0.0]   # theta, theta_dot, q, q_dot

encoders:           # sdc_hil.schema.encoders.EncoderParams (here: its defaults, as the scenarios;
                    # left out, RigConfig has ideal ones: no noise, velocity by difference)
  motor_counts_per_rev: 131072
  link_counts_per_rev: 131072
  noise_counts: 0.5
  velocity_filter_hz: 0.0
  velocity_source: tracking
  velocity_noise: 0.02
  motor_zero_counts: 0   # counts reported at the true angle 0 (absolute encoders read from
  link_zero_counts: 0    # where they were mounted; |n| < counts_per_rev); `calibrate zero` finds them

load:               # load motor; a LOAD_CMD frame overrides it
  kind: none        # none | step
  time: 1.6         # s
  magnitude: 0.0    # N m
  duration: 0.0     # s, 0 = to the end
  channel: link     # link | motor

drive:
  torque_limit: 12.0   # N m: commands beyond it are clipped, TORQUE_LIMITED set
  watchdog_s: 0.05     # s without a valid TORQUE_CMD while enabled -> WATCHDOG_TIMEOUT fault
  heartbeat_s: 0.1     # s between heartbeats, 0 = none
  application: on_receipt   # on_receipt: a torque acts when its command arrives (moteus, ODrive);
                            # synchronous: at the next SYNC (CiA 402 CST), one period of delay
  latency_s: 0.0       # s, on_receipt under the lockstep clock: where in the period (0..ts) the
                       # command lands; realtime measures it; must be 0 with synchronous
