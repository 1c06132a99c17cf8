# A sine that saturates at the link's limits (peaks 0.55 rad against +-0.5 rad), with a
# 6.66 N m link load toward the upper limit coming on while the joint rides the limit at
# 1.2 s, rising over 0.1 s (with a 50 ms rise even full reverse torque two samples late
# leaves q 0.8 mrad past the limit), and staying on: the controller rides the limit as the
# load arrives, then tracks the rest of the sine under it.
name: link_sine_load_at_peak
description: "sine 0.55 rad at 1 Hz saturating at the link limits +-0.5 rad, 6.66 N m link load on at the 1.2 s peak (0.1 s rise)"
duration: 3.0
trials: 3
seed: 21
limits: {lower: -0.5, upper: 0.5, output: link}
reference: {kind: sine, amplitude: 0.55, frequency: 1.0}
disturbance: {kind: step, time: 1.2, magnitude: 6.66, channel: link, rise_time: 0.1}
