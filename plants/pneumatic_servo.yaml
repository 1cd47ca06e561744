name: pneumatic_servo
description: >
  Rodless pneumatic cylinder of Lee and Chang (1998), Sec. 5 (600 mm stroke, 40 mm bore, 500 g piston,
  5 bar gauge supply, 700 l/min proportional 5/3 valve, 0.04313 mm encoder, 2 kHz). The paper cites Liu and
  Bobrow (1988), whose equations are not at hand; this is the standard model of Richer and Hurmuzlu
  (ASME JDSMC 122(3), 2000), with the paper's numbers where it gives them and assumed ones (below) elsewhere. States: position y [m],
  velocity v [m/s], chamber pressures pa, pb [Pa abs]. Input u in [-1, 1]: valve opening (u > 0 feeds
  chamber a and vents b). Design model (input-affine): the u > 0 flow paths with choked flow,
  mdot = CfAv u C1 Pu / sqrt(T). Simulated plant (simulation.plant): both flow paths selected by the sign
  of u, choked or subsonic flow, valve saturation, end stops and encoder quantisation. Assumed values
  (engineering guesses): dead volume V0 = 1e-5 m^3 per side, CfAv = 1.17e-5 m^2 (700 l/min
  at the assumed rating point), friction Fc = 15 N, vs = 0.01 m/s, cv = 40 N s/m, initial chamber pressures
  3.5e5 Pa. Output: the position counted from the power-up position `home` (an incremental encoder
  reads 0 there, and the generated controller starts its observer at 0), so the paper's 300 mm step is
  r = 0.3 from y = 0.15 m. Relative degree 3, b = (A/M) R sqrt(T) CfAv C1 (a_in Ps/Va + a_out pb/Vb) > 0.
states: [y, v, pa, pb]
inputs: [u]
outputs: [position]
parameters:
  M: 0.5            # piston mass [kg]
  A: 1.2566e-3      # piston area [m^2] (40 mm bore)
  S: 0.6            # stroke [m]
  V0: 1.0e-5        # dead volume per side [m^3] (assumed)
  R: 287            # gas constant of air [J/(kg K)]
  T: 293            # temperature [K]
  kh: 1.2           # heat transfer factor of the compression term (Richer and Hurmuzlu: alpha)
  a_in: 1.4         # heat transfer factor, charging
  a_out: 1.0        # heat transfer factor, venting
  CfAv: 1.17e-5     # discharge coefficient times the largest orifice area [m^2] (assumed)
  C1: 0.0404        # choked-flow constant sqrt(k/R (2/(k+1))^((k+1)/(k-1)))
  Ps: 6.013e5       # supply pressure [Pa abs]
  Fc: 15            # Coulomb friction [N] (assumed)
  vs: 0.01          # friction smoothing velocity [m/s] (assumed)
  cv: 40            # viscous friction [N s/m] (assumed)
  home: 0.15        # encoder zero: piston position at power-up [m] (incremental encoder)
f:
  - v
  - (A*(pa - pb) - Fc*tanh(v/vs) - cv*v)/M
  - -kh*pa*A*v/(V0 + A*y)
  - kh*pb*A*v/(V0 + A*(S - y))
g:
  - 0
  - 0
  - R*T/(V0 + A*y)*a_in*CfAv*C1*Ps/sqrt(T)
  - -R*T/(V0 + A*(S - y))*a_out*CfAv*C1*pb/sqrt(T)
h: [y - home]
operating_point: {y: 0.3, v: 0, pa: 3.5e5, pb: 3.5e5}
design:
  # Chosen by `search_tdo_designs` in studies/pneumatic_experiment.py (python -m studies.pneumatic_experiment DIR
  # writes the table): a grid over d, ds, a triple observer pole and alpha; the exact discrete loop check must hold
  # over the check region at 0.5 kg and 1.0 kg (b/b_hat in [0.079, 0.889] for this b_hat) with a margin of
  # 1.4 either way, the encoder's quantisation noise at the valve must stay below a std of 0.15; of those,
  # the best simulated tracking on the true plant at both masses. b_hat is the geometric centre of the
  # design's stable b/b_hat interval for that range.
  sample_time: 0.0005
  reference_model:
    coefficients: [-10000, -3500, -120]
    gain: 10000
  tdc:
    b_hat: 81500
    delay: 0.0005           # d = 1 sample
  tdo:
    poles: [-800, -800, -800]
    alpha: 0.2
    delay: 0.004            # ds = 8 samples
  input_limits: [-1, 1]
  precision: float
  check_region: {y: [0.05, 0.55], pa: [1.5e5, 6.0e5], pb: [1.5e5, 6.0e5]}
  numdiff: {cutoff: 80}     # the paper's filter for the comparison with numerical differentiation
  pid: {kp: 32, ki: 0, kd: 0.2, cutoff: 80}   # tuned by `tune_pid` (ITAE at 0.5 kg), kept for 1.0 kg
simulation:
  duration: 3.0
  initial_state: {y: 0.15, v: 0, pa: 3.5e5, pb: 3.5e5}   # y = home: the position output starts at 0
  reference: {kind: step, value: 0.3}
  integrator: rk4
  substeps: 10            # RK4 steps per sample: within 1.5e-8 m of 1000 steps over M 0.4-1.2 kg, Ps 4-7 bar (docs/sweep.md)
  plant:
    parameters:
      Patm: 1.013e5   # atmosphere [Pa abs]
      C2: 0.1562      # subsonic-flow constant sqrt(2k/(R (k-1)))
      Pcr: 0.528      # critical pressure ratio
      k: 1.4          # ratio of specific heats
    # Flow function phi(Pu, Pd) = Pu/sqrt(T) (c C1 + (1 - c) C2 q^(1/k) sqrt(1 - q^((k-1)/k))),
    # q = min(Pd/Pu, 1) = (Pd + Pu - abs(Pd - Pu))/(2 Pu) (one division), c = (1 + sign(Pcr - q))/2 (choked).
    # u+ = (u + abs(u))/2 opens supply->a and b->atmosphere; u- = (abs(u) - u)/2 the reverse.
    f:
      - v
      - (A*(pa - pb) - Fc*tanh(v/vs) - cv*v)/M
      - "R*T/(V0 + A*y)*CfAv*(a_in*(u + abs(u))/2*Ps/sqrt(T)*((1 + sign(Pcr - (pa + Ps - abs(pa - Ps))/(2*Ps)))/2*C1 + (1 - (1 + sign(Pcr - (pa + Ps - abs(pa - Ps))/(2*Ps)))/2)*C2*((pa + Ps - abs(pa - Ps))/(2*Ps))**(1/k)*sqrt(abs(1 - ((pa + Ps - abs(pa - Ps))/(2*Ps))**((k - 1)/k)))) - a_out*(abs(u) - u)/2*pa/sqrt(T)*((1 + sign(Pcr - (Patm + pa - abs(Patm - pa))/(2*pa)))/2*C1 + (1 - (1 + sign(Pcr - (Patm + pa - abs(Patm - pa))/(2*pa)))/2)*C2*((Patm + pa - abs(Patm - pa))/(2*pa))**(1/k)*sqrt(abs(1 - ((Patm + pa - abs(Patm - pa))/(2*pa))**((k - 1)/k))))) - kh*pa*A*v/(V0 + A*y)"
      - "R*T/(V0 + A*(S - y))*CfAv*(a_in*(abs(u) - u)/2*Ps/sqrt(T)*((1 + sign(Pcr - (pb + Ps - abs(pb - Ps))/(2*Ps)))/2*C1 + (1 - (1 + sign(Pcr - (pb + Ps - abs(pb - Ps))/(2*Ps)))/2)*C2*((pb + Ps - abs(pb - Ps))/(2*Ps))**(1/k)*sqrt(abs(1 - ((pb + Ps - abs(pb - Ps))/(2*Ps))**((k - 1)/k)))) - a_out*(u + abs(u))/2*pb/sqrt(T)*((1 + sign(Pcr - (Patm + pb - abs(Patm - pb))/(2*pb)))/2*C1 + (1 - (1 + sign(Pcr - (Patm + pb - abs(Patm - pb))/(2*pb)))/2)*C2*((Patm + pb - abs(Patm - pb))/(2*pb))**(1/k)*sqrt(abs(1 - ((Patm + pb - abs(Patm - pb))/(2*pb))**((k - 1)/k))))) + kh*pb*A*v/(V0 + A*(S - y))"
    input_limits: [-1, 1]
    end_stops:
      - {state: y, rate: v, limits: [0, 0.6]}
    quantization: 4.313e-5
