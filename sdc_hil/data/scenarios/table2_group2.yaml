# Table 2, group 2: the same load step at another operating instance: the joint comes from
# -0.2 rad and holds 0.45 rad when the load motor steps in.
name: table2_group2
description: "6.66 N m link-side load step at 1.6 s, holding 0.45 rad from -0.2 rad (limit 0.5 rad)"
duration: 3.0
trials: 3
seed: 21
plant: {initial_state: [-0.2, 0.0, -0.2, 0.0]}
limits: {lower: -0.5, upper: 0.5}
reference: {kind: hold, offset: -0.2, target: 0.45, start: 0.1, rise_time: 0.8}
disturbance: {kind: step, time: 1.6, magnitude: 6.66, channel: link}
