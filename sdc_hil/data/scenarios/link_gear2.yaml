# The link-equivalent rig at gear ratio 2 (see link_gear1.yaml).
name: link_gear2
description: "link-equivalent rig, gear ratio 2: sine 0.55 rad at 1 Hz against link limits +-0.5 rad"
duration: 3.0
trials: 3
seed: 41
plant: {J_m: 0.000135, N_m: 2.0, coulomb_motor: 0.005, viscous_motor: 0.00025,
        friction_smoothing: 0.02}
nominal: {J_0: 0.000175, N_m: 2.0}
limits: {lower: -0.5, upper: 0.5, output: link, torque_min: -6, torque_max: 6}
reference: {kind: sine, amplitude: 0.55, frequency: 1.0}
