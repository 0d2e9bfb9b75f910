# Ogunnaike-Ray 3x3 ethanol-water pilot column with the Lee & Park neural controller beside
# multi-loop PI. Deviation variables, time in minutes.
#   edge train config/ogunnaike-ray-neural.yaml     # 220 cycles, a new pattern each (below)
# (setpoint steps of 0.1 mole fraction on y1, y2 and 1 degC on y3: the simulator's
# `amplitudes` below, which the scenarios of `edge run` use too)
#   edge run config/ogunnaike-ray-neural.yaml --scenario mixed-test:1
#
# Plant: Ogunnaike, B. A., Lemaire, J. P., Morari, M. & Ray, W. H. (1983), "Advanced
# multivariable control of a pilot-plant distillation column", AIChE J. 29(4), 632-640; as
# reproduced in Ogunnaike & Ray, "Process Dynamics, Modeling, and Control" (1994), and in
# Luyben (1986) below. y1 overhead ethanol mole fraction, y2 side-stream ethanol mole
# fraction, y3 temperature on tray 19 (degC, the bottoms composition); u1 reflux flow, u2
# side-stream draw, u3 reboiler steam pressure; d1 feed flow, d2 feed temperature.
# Process transfer functions (u -> y): transcribed from memory of the widely reproduced
# matrix. Checked against the one public transcription found (issue 12 search, Dec 2026): the
# MATLAB reproduction of "Centralized PI controller design method for MIMO processes based on
# frequency response approximation" in github.com/dkl5m/control-systems-studies
# (CS_classes/dead_time_process_introduction-ufc/final_project/example2/g2.m) has G11, G12, G13,
# G21, G22, G23 and G33 digit for digit as below, but G31 = -34.68 e^(-7 s)/(8.1 s + 1) and
# G32 = 46.2 e^(-7 s)/(10.9 s + 1): other dead times and tau31 than the 9.2 / 9.4 min and
# 8.15 min here. 9.2 / 9.4 / 8.15 are kept (the values most often quoted for Ogunnaike et al.
# 1983, and the ones the issue's reviewer quoted); the original paper was not at hand, so row 3
# columns 1-2 remain UNVERIFIED. Self-consistency: a unit step in u1 gives y1(10 min) =
# 0.66 (1 - e^(-7.4/6.7)) = 0.44129, and a unit step in u3 gives y3(10 min) = 0.5655 through
# the lead-lag channel (tests/test_columns.py).
# Disturbance transfer functions (d -> y): as commonly reproduced with the model; I am NOT
# certain of every digit (in particular the two lead-lag feed-temperature channels): treat
# them as representative, not as a transcription verified against the original paper.
#
# PI tunings: the BLT tunings of Luyben, W. L. (1986), "Simple method for tuning SISO
# controllers in multivariable systems", Ind. Eng. Chem. Process Des. Dev. 25, 654-660
# (detuning factor F = 2.15): Kc = 1.51, -0.295, 2.63; tauI = 16.4, 18.0, 6.61 min. Written
# down from memory of that table; NOT verified against the paper (no copy of its table was found
# in the searchable corpora; the same table's Wood-Berry row, Kc 0.375 / -0.075, tauI 8.29 /
# 23.6 min, is quoted as "BLT tuning Luyben, W. L. (1986)" in github.com/diegotrica/LMI_PIDloops,
# WoodBerry/yalmip/yalmip_exWB_tune.m, which matches memory of that paper). Checked here with a
# closed-loop step test: every loop settles (tests/test_columns.py).
# dead_time of each loop (below): the diagonal channel's delay; the neural learning delay is
# derived from it, and `edge train` checks it against a bump test on this model.
sample_period: 1 min

run:
  duration: 900 min
  clock: auto
  out_dir: runs/ogunnaike-ray

drivers:
  plant:
    type: simulator
    options:
      plant:
        model: null
        outputs: [y1, y2, y3]
        manipulated: [u1, u2, u3]
        disturbances: [d1, d2]
        channels:
          # columns: u1, u2, u3, d1 (feed flow), d2 (feed temperature)
          - - {gain: 0.66, tau: 6.7 min, delay: 2.6 min}
            - {gain: -0.61, tau: 8.64 min, delay: 3.5 min}
            - {gain: -0.0049, tau: 9.06 min, delay: 1 min}
            - {gain: 0.14, tau: 6.2 min, delay: 12 min}
            - {num: [-0.028952, -0.0011], den: [114.8455, 22.48, 1], delay: 3.3 min, time_unit: 1 min}  # -0.0011 (26.32 s + 1) / ((7.85 s + 1)(14.63 s + 1))
          - - {gain: 1.11, tau: 3.25 min, delay: 6.5 min}
            - {gain: -2.36, tau: 5 min, delay: 3 min}
            - {gain: -0.01, tau: 7.09 min, delay: 1.2 min}
            - {gain: 0.53, tau: 6.9 min, delay: 10.5 min}
            - {num: [-0.062784, -0.0032], den: [65.1726, 16.23, 1], delay: 1.2 min, time_unit: 1 min}  # -0.0032 (19.62 s + 1) / ((7.29 s + 1)(8.94 s + 1))
          - - {gain: -34.68, tau: 8.15 min, delay: 9.2 min}
            - {gain: 46.2, tau: 10.9 min, delay: 9.4 min}
            - {num: [10.1007, 0.87], den: [73.132, 22.69, 1], delay: 1 min, time_unit: 1 min}  # 0.87 (11.61 s + 1) / ((3.89 s + 1)(18.8 s + 1))
            - {gain: -11.54, tau: 7.01 min, delay: 0.6 min}
            - {gain: 0.32, tau: 7.76 min, delay: 2.6 min}
        noise_std: 0.0
        seed: 0
      scenario: training:1
      # step sizes of the random scenarios (training:SEED, servo-test:SEED, ...), for `edge run`
      # and `edge train` alike: 0.1 mole fraction on y1 / y2, 1 degC on y3, feed 0.5 / 1; unit
      # steps on every output would saturate the PI, the column being strongly coupled
      amplitudes: {setpoints: [0.1, 0.1, 1.0], disturbances: [0.5, 1.0]}

tags:
  y1: {driver: plant, address: y1, limits: [-50, 50], description: overhead ethanol}
  y2: {driver: plant, address: y2, limits: [-50, 50], description: side-stream ethanol}
  y3: {driver: plant, address: y3, limits: [-200, 200], description: tray-19 temperature}
  r1: {driver: plant, address: r1}
  r2: {driver: plant, address: r2}
  r3: {driver: plant, address: r3}
  r1_next: {driver: plant, address: r1.next}
  r2_next: {driver: plant, address: r2.next}
  r3_next: {driver: plant, address: r3.next}
  d1: {driver: plant, address: d1, description: feed flow (measured)}
  d2: {driver: plant, address: d2, description: feed temperature (measured)}
  u1: {driver: plant, address: u1, writable: true, readback: true, limits: [-20, 20], description: reflux}
  u2: {driver: plant, address: u2, writable: true, readback: true, limits: [-20, 20], description: side-stream draw}
  u3: {driver: plant, address: u3, writable: true, readback: true, limits: [-20, 20], description: steam pressure}

loops:
  - {name: top, pv: y1, sp: r1, sp_next: r1_next, out: u1, kc: 1.51, ti: 16.4 min, dead_time: 2.6 min, failsafe: {action: hold}}
  - {name: side, pv: y2, sp: r2, sp_next: r2_next, out: u2, kc: -0.295, ti: 18.0 min, dead_time: 3 min, failsafe: {action: hold}}
  - {name: bottom, pv: y3, sp: r3, sp_next: r3_next, out: u3, kc: 2.63, ti: 6.61 min, dead_time: 1 min, failsafe: {action: hold}}

disturbances: [d1, d2]

# The default preset with no number of this column in the neural block: eta_period, lag ages,
# alpha, output bounds (from the recorded U spans) and spans are the preset's own; the learning
# delays come from the loops' dead_time (docs/NEURAL.md, "Other plants"); the settings beside
# the preset are the credit rule and the setpoint spans. The performance guard is on (the default).
neural:
  preset: lee-park-2000-ff2
  # every loop's error credited through the whole recorded pulse-response matrix (no plant
  # number: `edge train` records the matrix and each loop's PI-only P + D energy). Chosen
  # because `edge train` measures that loop 1's own P + D action sees 9-23 % of what Un1 does
  # (Un1 and Un2 move y3 35-46 x their own outputs): loop-by-loop credit is then not a descent
  # direction (docs/NEURAL.md, fourth round; validation seeds 1-8)
  credit: coupled
  # ... and decoupled (a damped Gauss-Newton step through the same recorded matrix and
  # energies; no plant number): Un1 and Un2 both move mostly y3 (their weighted responses
  # correlate at -0.84), so the plain gradient trades y1 against y3; 3 is the damping chosen on
  # validation (seeds 1-8, training patterns 0 and 1; docs/neural/round5-coupled.md)
  credit_decouple: 3.0
  # the network's setpoint inputs (and the announced change dr, which takes r's span) in the
  # column's setpoint ranges, the amplitudes `edge train` is given above: with the preset's span
  # of 1, r1 and r2 (0.1 mole fraction) reached the network 10 x smaller than r3 and learned
  # 100 x slower, and the network did nothing for servo on y1 / y2 (round 5, validation)
  span: {r: [0.1, 0.1, 1.0]}
  # each output's bound 0.5 x the PI's U span on the training pattern (the preset: 0.6; Un3's
  # bound 4.9 instead of 5.9): with the spans and the decoupling, 0.4-0.5 leave no validation
  # test above PI, 0.3 / 0.6 / 1.0 leave 1 / 4 / 8 of 48 (docs/neural/round5-coupled.md)
  output_fraction: 0.5
  # the linear feed-forward path on the announced setpoint change, as in woodberry-neural.yaml:
  # validation (patterns 0 and 1) servo 0.505 / 0.251 / 0.361 -> 0.438 / 0.222 / 0.329, mixed
  # 0.495 / 0.243 / 0.373 -> 0.429 / 0.235 / 0.394, worst test 0.964 -> 0.714
  # (benchmarks/results/choices_coupled5_ff.md)
  ff_horizon: 2
  ff_rate: 3
  ff_bound: 2
  ff_decay: 0
  checkpoint: runs/ogunnaike-ray-neural.npz
  checkpoint_interval: 60 min
  learning_rate_scale: 0.33
  # edge run starts the trained network frozen: on this column learning during operation, even
  # at 0.33 x, does worse than the frozen network (round 4, validation seeds 1-8: regulatory
  # 1.20 / 0.75 / 0.84 x PI learning against 0.35 / 0.19 / 0.48 frozen;
  # benchmarks/choices/runtime.py); an operator, the face or a learn_tag can switch learning on
  initial_state: frozen
  # edge train: a new training pattern every cycle, 220 cycles (the flags --pattern-every and
  # --cycles win). One pattern repeated taught the network a wrong response to the feed
  # temperature (d2) from that pattern's few d2 steps; with new patterns the network is better on
  # every mean, and at 220 cycles still improving (regulatory, validation seeds 1-40, patterns 0
  # and 1: 11 -> 4 of 80 tests above PI; docs/neural/round6-patterns.md)
  training_pattern_every: 1
  training_cycles: 220
  # The performance guard keeps its defaults (tolerance 1, floor 0.05). Without the floor its early
  # verdicts switched this network off on 4 of 80 regulatory validation tests (10-30 min after a
  # feed-temperature step, whose PI-only y1 error is almost nothing), which then ended up to 1.7 %
  # above PI; a larger tolerance (4) left none but no longer caught a network pushing the wrong way
  # (benchmarks/results/choices_guard6.md). The floor asks that an excess also be 5 % of the PI-only
  # ISE of a setpoint step of the loop's span (span.r above): no validation test trips, and the
  # wrong-way network still does in every test (benchmarks/results/choices_floor7.md)
