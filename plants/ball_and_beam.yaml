name: ball_and_beam
description: >
  Ball and beam (Hauser, Sastry and Kokotovic, IEEE TAC 37(3), 1992, "Nonlinear control via
  approximate input-output linearization: the ball and beam example"). x1, x2: ball position and
  velocity; x3, x4: beam angle and rate; u: beam angular acceleration. y''' contains u through
  b = 2*beta*x1*x4, which vanishes at the origin: the generic relative degree 3 is not well defined
  at the operating point (the paper's point). beta = M/(Jb/R^2 + M); gamma is gravity (named like a
  SymPy built-in on purpose).
states: [x1, x2, x3, x4]
inputs: [u]
outputs: [y]
parameters: {beta: 0.7143, gamma: 9.81}
f: [x2, beta*(x1*x4**2 - gamma*sin(x3)), x4, 0]
g: [0, 0, 0, 1]
h: [x1]
