# Table 2 group 1 at 500 Hz, with the tuning a one-period (2 ms) input delay needs: r 16x the
# 1 kHz value and a faster link channel in the DOB (docs/controller.md, "500 Hz on a
# synchronous drive"). With the paper's tuning the delayed loop limit-cycles at 2 ms.
name: table2_group1_500hz
description: "6.66 N m link-side load step at 1.6 s, holding 0.47 rad (limit 0.5 rad), at 500 Hz"
duration: 3.0
trials: 3
seed: 11
ts: 0.002
plant: {substeps: 20}
limits: {lower: -0.5, upper: 0.5}
reference: {kind: hold, offset: 0.0, target: 0.47, start: 0.2, rise_time: 0.6}
disturbance: {kind: step, time: 1.6, magnitude: 6.66, channel: link}
controller: {r: 0.16, pole_link: -300}
