# Table 1, experiment 1: persistent parametric uncertainty, angle limits +-0.5 rad.
# True rig: link inertia +50 % (a payload), stiffness -12 %, motor inertia -23 %, friction the
# nominal model does not have. The reference peaks at 0.55 rad, beyond the limit, so the CBF is active at every peak.
name: table1_limit_0.50
description: "Parametric uncertainty (inertias, stiffness, friction), angle limits +-0.50 rad"
duration: 4.0
trials: 3
seed: 1
plant: {J_m: 0.54e-3, I_m: 1.5e-3, K_m: 34.0, N_m: 1.0, coulomb_motor: 0.2, viscous_motor: 5.0e-3,
        coulomb_link: 0.05, viscous_link: 2.0e-3, friction_smoothing: 0.02}
nominal: {J_0: 0.70e-3, I_m: 1.0e-3, K_m: 38.5, N_m: 1.0}
limits: {lower: -0.5, upper: 0.5, torque_min: -12.0, torque_max: 12.0}
reference: {kind: sine, amplitude: 0.55, frequency: 1.0}
