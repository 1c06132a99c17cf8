# The link-equivalent rig at gear ratio 50 (see link_gear1.yaml).
name: link_gear50
description: "link-equivalent rig, gear ratio 50: sine 0.55 rad at 1 Hz against link limits +-0.5 rad"
duration: 3.0
trials: 3
seed: 41
plant: {J_m: 2.16e-07, N_m: 50.0, coulomb_motor: 0.0002, viscous_motor: 4e-07,
        friction_smoothing: 0.5}
nominal: {J_0: 2.8e-07, N_m: 50.0}
limits: {lower: -0.5, upper: 0.5, output: link, torque_min: -0.24, torque_max: 0.24}
reference: {kind: sine, amplitude: 0.55, frequency: 1.0}
