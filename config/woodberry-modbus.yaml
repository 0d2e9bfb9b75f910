# The same Wood & Berry controller as woodberry-sim.yaml, with every signal through
# Modbus TCP. The register map is the one `edge sim serve --protocol modbus` serves
# (docs/MODBUS.md): input registers Y, D, R, R.next as float32 from 0; holding
# registers U as float32 from 0. Two terminals:
#
#   edge sim serve --protocol modbus --port 5020 --config config/woodberry-sim.yaml --lockstep
#   edge run config/woodberry-modbus.yaml
#
# With --lockstep the plant advances one sample each time this controller has written
# u1 and u2, so the run is deterministic; the simulated clock makes it run as fast as
# `speed` allows. Against a real plant: point host/port at the device, set
# `clock: wall`, delete `speed` and `peer: lockstep-simulator` (`edge validate` refuses
# the simulated clock against a device, and a speed on the wall clock), and map the
# addresses to the device's register list.
sample_period: 1 min

run:
  duration: 900 min
  clock: simulated           # lockstep demo (needs `peer: lockstep-simulator` below); a real plant
                             # needs `clock: wall` and no `speed`
  speed: 0                   # as fast as the lockstep server answers (900 samples in a few seconds);
                             # `--speed 60` watches it at 60x real time (900 min in 15 min)
  out_dir: runs/modbus
  watchdog: [k]              # a stalled plant (k frozen) puts the loops in fail-safe

drivers:
  plant:
    type: modbus
    peer: lockstep-simulator  # behind it `edge sim serve --lockstep`, one sample per write: so the
                              # simulated clock may run it (a real device: delete this line)
    options:
      host: 127.0.0.1
      port: 5020
      device_id: 1
      timeout: 1 s           # one read or write cycle, reconnect attempt included
      reconnect_min: 0.5 s   # backoff after failed connects: doubling, with jitter
      reconnect_max: 30 s

tags:
  y1: {driver: plant, address: {table: input, address: 0, type: float32}, unit: mol%, limits: [-20, 20], max_age: 3 min, description: overhead methanol}
  y2: {driver: plant, address: {table: input, address: 2, type: float32}, unit: mol%, limits: [-20, 20], max_age: 3 min, description: bottoms methanol}
  d:  {driver: plant, address: {table: input, address: 4, type: float32}, unit: lb/min, max_age: 3 min, description: feed flow (measured)}
  r1: {driver: plant, address: {table: input, address: 6, type: float32}, unit: mol%}
  r2: {driver: plant, address: {table: input, address: 8, type: float32}, unit: mol%}
  r1_next: {driver: plant, address: {table: input, address: 10, type: float32}, unit: mol%}
  r2_next: {driver: plant, address: {table: input, address: 12, type: float32}, unit: mol%}
  # the plant's sample counter: unchanged for 3 min while the loops move their outputs is
  # UNCERTAIN, for 6 min BAD; as a run.watchdog tag its BAD fails safe every loop of `plant`
  k:  {driver: plant, address: {table: input, address: 14, type: uint32}, frozen_after: 3 min, description: plant samples advanced}
  u1: {driver: plant, address: {table: holding, address: 0, type: float32}, writable: true, readback: true, unit: lb/min, limits: [-1.9, 1.9], description: reflux}
  u2: {driver: plant, address: {table: holding, address: 2, type: float32}, writable: true, readback: true, unit: lb/min, limits: [-1.7, 1.7], description: steam}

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
