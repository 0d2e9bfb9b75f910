# Wood & Berry methanol-water column on the in-process simulator (the default demo).
# Deviation variables: y in mol%, u and d in lb/min. Paper tuning (Wood & Berry 1973,
# used by Lee & Park 2000). Change sample_period to "3 min" for the paper's period.
sample_period: 1 min

run:
  duration: 900 min          # one pass of the training pattern below
  clock: auto                # simulated: every driver is in-process
  out_dir: runs/latest       # trend.csv, trend.png, summary.json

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
  # readback: the loops start from the value the plant holds (docs/CONFIG.md, "Start and restart")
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
    failsafe: {action: hold}
  - name: bottom
    pv: y2
    sp: r2
    sp_next: r2_next
    out: u2
    kc: -0.04               # reverse acting: more steam lowers bottoms methanol
    ti: 2.67 min
    failsafe: {action: hold}

disturbances: [d]
