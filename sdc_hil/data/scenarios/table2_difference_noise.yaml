# Beyond the paper: Table 2 group 1 on the sensors of a rig without a drive-side velocity
# estimator. Velocities are backward differences of the counts, and both encoders carry 5
# counts (std) of noise: about 0.34 rad/s of noise on each difference velocity. The estimator
# defaults to the Kalman filter here (controller.estimator, docs/controller.md, "Estimator").
name: table2_difference_noise
description: "Table 2 group 1 with difference velocities and 5 counts of encoder noise"
duration: 3.0
trials: 3
seed: 11
limits: {lower: -0.5, upper: 0.5}
reference: {kind: hold, offset: 0.0, target: 0.47, start: 0.2, rise_time: 0.6}
disturbance: {kind: step, time: 1.6, magnitude: 6.66, channel: link}
encoders: {noise_counts: 5.0, velocity_source: difference}
