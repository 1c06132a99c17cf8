# A load beyond the torque bound near the limit: the load motor pushes the link with 6.66 N m
# for 20 ms while the drive can give 6 N m, so no input keeps a hard CBF satisfied. The soft CBF keeps
# the QP feasible (slack steps are reported); the hard variant reports solver failures.
name: infeasible_load
description: "6.66 N m, 20 ms link load pulse (torque bound 6 N m) at 1.0 s while holding 0.48 rad"
duration: 2.0
trials: 1
seed: 31
controllers: [sdc_mpc, sdc_mpc_hard]
limits: {lower: -0.5, upper: 0.5, torque_min: -6.0, torque_max: 6.0}
reference: {kind: hold, offset: 0.0, target: 0.48, start: 0.1, rise_time: 0.5}
disturbance: {kind: step, time: 1.0, magnitude: 6.66, duration: 0.02, channel: link}
