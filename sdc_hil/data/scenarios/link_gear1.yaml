# The link-equivalent rig family (with link_gear2 and link_gear50): the same joint seen from
# the link, at gear ratios 1, 2 and 50. A gear ratio N scales the rotor inertia and motor
# friction by 1/N^2 (viscous) and 1/N (Coulomb), the torque bounds by 1/N, and leaves the
# link side as it is, so the joint-side dynamics are identical. With the weights in joint
# units (schema/controller.py) the default settings are the same closed loop at every N.
name: link_gear1
description: "link-equivalent rig, gear ratio 1: sine 0.55 rad at 1 Hz against link limits +-0.5 rad"
duration: 3.0
trials: 3
seed: 41
plant: {J_m: 0.54e-3, N_m: 1.0, coulomb_motor: 0.01, viscous_motor: 1.0e-3}
nominal: {J_0: 0.70e-3, N_m: 1.0}
limits: {lower: -0.5, upper: 0.5, output: link, torque_min: -12.0, torque_max: 12.0}
reference: {kind: sine, amplitude: 0.55, frequency: 1.0}
