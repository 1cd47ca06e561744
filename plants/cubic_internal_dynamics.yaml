name: cubic_internal_dynamics
description: >
  Slotine and Li, Applied Nonlinear Control (1991), Sec. 6.1.3 (internal dynamics): x1' = x2**3 + u,
  x2' = u, y = x1. Relative degree 1; with eta = x1 - x2 the zero dynamics are eta' = -eta**3,
  asymptotically but not exponentially stable: the linearization has eigenvalue 0 and cannot
  decide (classification inconclusive).
states: [x1, x2]
inputs: [u]
outputs: [y]
f: [x2**3, 0]
g: [1, 1]
h: [x1]
