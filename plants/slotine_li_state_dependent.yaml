name: slotine_li_state_dependent
description: >
  Slotine and Li, Applied Nonlinear Control (1991), Example 6.2: x1' = -2 x1 + a x2 + sin x1,
  x2' = -x2 cos x1 + cos(2 x1) u, with a state-dependent input vector g = [0, cos(2 x1)]. With
  y = x1 the relative degree is 2 = n and b = a cos(2 x1), well defined at the origin (b = a).
states: [x1, x2]
inputs: [u]
outputs: [y]
parameters: {a: 1.5}
f: [-2*x1 + a*x2 + sin(x1), -x2*cos(x1)]
g: [0, cos(2*x1)]
h: [x1]
