# Vinante-Luyben 2x2 column with the Lee & Park neural controller beside multi-loop PI.
# Deviation variables, time in minutes.
#   edge train config/vinante-luyben-neural.yaml     # 110 cycles, a new pattern each (below)
#   edge run config/vinante-luyben-neural.yaml --scenario servo-test:1
#
# Plant: Vinante, C. D. & Luyben, W. L. (1972), "Experimental studies of distillation
# decoupling", Kem. Teollisuus 29, 499-514; as reproduced in Luyben (1986) below. y1 top
# tray temperature, y2 bottom tray temperature; u1 reflux, u2 reboiler heat input.
# Transfer functions transcribed from memory of the widely reproduced matrix; NOT verified:
# no public transcription of this matrix was found in the searchable corpora (issue 12
# search, Dec 2026). Checked here for self-consistency with a step test: a unit step in u1
# gives y1(10 min) = -2.2 (1 - e^(-9/7)) = -1.5918 (tests/test_columns.py).
# No disturbance model is given here: I do not know a published one for this column, so
# none is invented. Its benchmark has servo tests only ("mixed" = servo on this plant).
#
# PI tunings: the BLT tunings of Luyben, W. L. (1986), "Simple method for tuning SISO
# controllers in multivariable systems", Ind. Eng. Chem. Process Des. Dev. 25, 654-660:
# Kc = -1.07, 1.97; tauI = 7.1, 2.58 min. Written down from memory of that table; NOT
# verified against the paper (not found in the searchable corpora).
# dead_time of each loop (below): the diagonal channel's delay, from which the neural
# learning delay is derived; `edge train` checks it against a bump test on this model.
# Checked here with a closed-loop step test: both loops settle (tests/test_columns.py).
sample_period: 1 min

run:
  duration: 900 min
  clock: auto
  out_dir: runs/vinante-luyben

drivers:
  plant:
    type: simulator
    options:
      plant:
        model: null
        outputs: [y1, y2]
        manipulated: [u1, u2]
        channels:
          - - {gain: -2.2, tau: 7 min, delay: 1 min}
            - {gain: 1.3, tau: 7 min, delay: 0.3 min}
          - - {gain: -2.8, tau: 9.5 min, delay: 1.8 min}
            - {gain: 4.3, tau: 9.2 min, delay: 0.35 min}
        noise_std: 0.0
        seed: 0
      scenario: training:1

tags:
  y1: {driver: plant, address: y1, limits: [-50, 50], description: top tray temperature}
  y2: {driver: plant, address: y2, limits: [-50, 50], description: bottom tray temperature}
  r1: {driver: plant, address: r1}
  r2: {driver: plant, address: r2}
  r1_next: {driver: plant, address: r1.next}
  r2_next: {driver: plant, address: r2.next}
  u1: {driver: plant, address: u1, writable: true, readback: true, limits: [-10, 10], description: reflux}
  u2: {driver: plant, address: u2, writable: true, readback: true, limits: [-10, 10], description: reboiler heat}

loops:
  - {name: top, pv: y1, sp: r1, sp_next: r1_next, out: u1, kc: -1.07, ti: 7.1 min, dead_time: 1 min, failsafe: {action: hold}}
  - {name: bottom, pv: y2, sp: r2, sp_next: r2_next, out: u2, kc: 1.97, ti: 2.58 min, dead_time: 0.35 min, failsafe: {action: hold}}

disturbances: []

# The default preset with nothing of this column in the neural block; learning delays from the
# loops' dead_time (docs/NEURAL.md, "Other plants"). The performance guard is on (the default).
neural:
  preset: lee-park-2000-ff2
  checkpoint: runs/vinante-luyben-neural.npz
  checkpoint_interval: 60 min
  learning_rate_scale: 0.33
  # edge train: a new training pattern every cycle (the paper repeats one; --pattern-every wins):
  # servo 0.392 / 0.163 -> 0.383 / 0.136 on validation (docs/neural/round6-patterns.md)
  training_pattern_every: 1
  # the linear feed-forward path on the announced setpoint change, as in woodberry-neural.yaml
  # (validation servo 0.488 / 0.307 -> 0.387 / 0.175; docs/neural/round5-servo.md)
  ff_horizon: 2
  ff_rate: 3
  ff_bound: 2
  ff_decay: 0
