name: flexible_joint
description: >
  Single-link manipulator with a flexible joint (Spong 1987; Khalil, Nonlinear Systems, 3rd ed.,
  Example 13.3; Slotine and Li 1991, Example 6.10). x1, x2: link angle and rate; x3, x4: motor angle
  and rate. The output is the link angle; relative degree 4 = n (fully feedback linearizable),
  b = S/(I*J). Parameters are deliberately named like SymPy built-ins: I (link inertia), J (rotor
  inertia), S (joint stiffness), N (M g L, the gravity torque).
states: [x1, x2, x3, x4]
inputs: [u]
outputs: [y]
parameters: {I: 0.031, J: 0.004, S: 7.13, N: 0.8}
f: [x2, -N/I*sin(x1) - S/I*(x1 - x3), x4, S/J*(x1 - x3)]
g: [0, 0, 0, 1/J]
h: [x1]
