# Table 2, group 1: a 6.66 N m step of the load motor on the link side at t = 1.6 s,
# while the joint holds 0.47 rad, 30 mrad below its upper limit: the load pushes it at the limit.
name: table2_group1
description: "6.66 N m link-side load step at 1.6 s, holding 0.47 rad (limit 0.5 rad)"
duration: 3.0
trials: 3
seed: 11
limits: {lower: -0.5, upper: 0.5}
reference: {kind: hold, offset: 0.0, target: 0.47, start: 0.2, rise_time: 0.6}
disturbance: {kind: step, time: 1.6, magnitude: 6.66, channel: link}
