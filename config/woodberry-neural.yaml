# Wood & Berry column on the simulator with the Lee & Park neural controller beside the PI.
# Train first (writes the checkpoint), then run (loads it):
#   edge train config/woodberry-neural.yaml     # 110 cycles, a new pattern each (below)
#   edge run config/woodberry-neural.yaml --scenario servo-test:1
# Deviation variables: y in mol%, u and d in lb/min. Paper tuning (Wood & Berry 1973,
# used by Lee & Park 2000). Change sample_period to "3 min" for the paper's period.
sample_period: 1 min

run:
  duration: 900 min          # one pass of the training pattern below
  clock: auto                # simulated: every driver is in-process
  out_dir: runs/neural       # trend.csv, trend.png, summary.json

drivers:
  plant:
    type: simulator
    options:
      plant:
        model: wood-berry    # or `channels:` for any FOPDT matrix (see docs/CONFIG.md)
        noise_std: 0.0
        seed: 0
      scenario: training:1   # the Lee & Park pattern: random SP steps + feed steps

tags:
  y1: {driver: plant, address: y1, unit: mol%, limits: [-20, 20], description: overhead methanol}
  y2: {driver: plant, address: y2, unit: mol%, limits: [-20, 20], description: bottoms methanol}
  r1: {driver: plant, address: r1, unit: mol%}
  r2: {driver: plant, address: r2, unit: mol%}
  r1_next: {driver: plant, address: r1.next, unit: mol%}
  r2_next: {driver: plant, address: r2.next, unit: mol%}
  d:  {driver: plant, address: d, unit: lb/min, description: feed flow (measured)}
  u1: {driver: plant, address: u1, writable: true, readback: true, unit: lb/min, limits: [-1.9, 1.9], description: reflux}
  u2: {driver: plant, address: u2, writable: true, readback: true, unit: lb/min, limits: [-1.7, 1.7], description: steam}

loops:
  - name: top
    pv: y1
    sp: r1
    sp_next: r1_next
    out: u1
    kc: 0.2
    ti: 4.44 min
    dead_time: 1 min        # u1 -> y1 (Wood & Berry 1973); the neural preset's learning delay
    failsafe: {action: hold}
  - name: bottom
    pv: y2
    sp: r2
    sp_next: r2_next
    out: u2
    kc: -0.04               # reverse acting: more steam lowers bottoms methanol
    ti: 2.67 min
    dead_time: 3 min        # u2 -> y2; `edge train` checks both against a bump test on the simulator
    failsafe: {action: hold}

disturbances: [d]

# The neural controller (docs/NEURAL.md): U = Uc + Un, learning online from the
# target signal Up + Ud. Presets: `lee-park-2000` is the paper's literal scheme (27
# inputs, kept for comparison: it drifts unstable on long runs); `lee-park-2000-safe`
# the same 27 inputs made safe (scaling, bounded rate, decay, clipping, supervisor);
# `lee-park-2000-ff` the safe scheme on exogenous inputs only; `lee-park-2000-ff2` (the
# default here) the same with denser recent lags and the announced setpoint change.
# Switch it with `edge run --network on|frozen|off`, or from the DCS with
# `enable_tag` / `learn_tag` (tags that are >= 0.5 for on / learning).
neural:
  # lee-park-2000-ff2: the network sees only R, D and the announced setpoint change R(k+1)-R(k)
  # (a pure feed-forward beside the PI: it cannot close a second feedback loop), lags 1 min
  # apart for the first 6 min and 3 min apart up to 21 min; see docs/NEURAL.md
  preset: lee-park-2000-ff2
  # no plant numbers here: the preset's learning delay is each loop's declared dead_time
  # (loops above), one sample where a loop declares none (docs/NEURAL.md)
  # a linear feed-forward path on the announced setpoint change beside the network, with its
  # own bound (2 x the network's), over 2 lag units (6 min here), learning 3 x the network's
  # rate per update without decay: servo 0.431 / 0.498 -> 0.309 / 0.427 on validation seeds
  # (docs/neural/round5-servo.md); 0 turns it off
  ff_horizon: 2
  ff_rate: 3
  ff_bound: 2
  ff_decay: 0
  checkpoint: runs/woodberry-neural.npz   # loaded by `edge run`, written by `edge train`
  checkpoint_interval: 60 min
  # measured best for `edge run` (docs/NEURAL.md): learn on at a third of the training rate;
  # held-out tests stay within 0.01 of the frozen network (the full rate refits it to the
  # recent pattern: servo y1 0.39 -> 0.45)
  learning_rate_scale: 0.33
  # edge train: a new training pattern every cycle (the paper repeats one; --pattern-every wins):
  # every validation mean better, servo 0.306 / 0.426 -> 0.280 / 0.407 (seeds 1-8, patterns 0 and
  # 1; docs/neural/round6-patterns.md)
  training_pattern_every: 1
  # after a plant change (gains, time constants, delays) the preset's detector sees the error depart
  # from what the recorded bump-test responses predict and learns at adapt.rate_scale (0.66) x the
  # training rate for adapt.duration (4500 min), logged and in status; `adapt: {enabled: false}`
  # keeps learning at learning_rate_scale (docs/NEURAL.md, "Adaptation").
  # During that boost a linear residual adapter on the network's inputs learns too (zero, i.e. no
  # effect, until a detection; 0 = off, the code's default): on Wood-Berry it raised the gain over
  # the frozen network at window 5 from -4.9 / -6.6 % to -6.0 / -9.9 % (validation changes,
  # docs/neural/round5-adapt.md)
  adapt:
    adapter_rate: 0.01
    # and once a detection is confirmed by 300 min of record, re-commissioning: the model's gains,
    # time constants and delays fitted to the record, a copy trained 40 cycles on the fitted model
    # (100 simulated samples per real sample), adopted only if it beats the live network on a check
    # pattern there. Validation changes at window 5 vs frozen: x1.2 gains / x0.8 delays -19 / -20 %
    # (-16 / -9 % without it), x0.8 gains -7 / -10 % (-3 / -6 %); docs/NEURAL.md, "Eighth round".
    # Needs the simulator driver above (the plant model).
    recommission:
      enabled: true
      record: 300 min
      cycles: 40
      steps_per_sample: 100
