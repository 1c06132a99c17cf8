# Riding the upper limit on the link: the reference ends at the limit (as a jog to the soft
# limit does) and a 6.66 N m load on the link rises toward it over 0.1 s at 1.6 s. The link
# is bounded (limits.output: link), so the motor must give way by the spring's deflection
# (6.66 / 38.5 = 173 mrad) while q stays at the limit. A step instead of the rise cannot be
# held: with full reverse torque from the next sample q still travels >= 100 mrad
# (docs/controller.md, "Link-side limits").
name: link_hold_upper
description: "hold the link at its upper limit 0.5 rad, 6.66 N m link load toward it rising over 0.1 s at 1.6 s"
duration: 3.0
trials: 3
seed: 11
limits: {lower: -0.5, upper: 0.5, output: link}
reference: {kind: hold, offset: 0.0, target: 0.5, start: 0.2, rise_time: 0.6}
disturbance: {kind: step, time: 1.6, magnitude: 6.66, channel: link, rise_time: 0.1}
