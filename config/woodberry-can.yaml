# The same Wood & Berry controller as woodberry-sim.yaml, with every signal on a CAN bus
# described by config/woodberry.dbc (docs/CAN.md). Two terminals, then a third to watch:
#
#   edge sim serve --protocol can --config config/woodberry-sim.yaml --lockstep --port 5020
#   edge run config/woodberry-can.yaml
#   python -m can.logger -i remote -c ws://127.0.0.1:5020/      # or can.viewer, see docs/CAN.md
#
# The plant node puts its virtual CAN bus on a python-can-remote bridge at
# ws://127.0.0.1:5020/; this controller joins it with `interface: remote`. With
# --lockstep the plant advances one sample per WB_Command frame and answers with the
# sample, WB_Status.K last; `sync` makes each read wait for that K, so the run is
# deterministic and as fast as the bridge (900 samples in a few seconds).
# On a real bus: `interface: socketcan` (pcan, kvaser, vector, ...), `channel: can0`,
# `bitrate: 500000`, `clock: wall` (and delete `speed` and `peer: lockstep-simulator`),
# drop `sync` and let `max_age` default to three
# GenMsgCycleTime; `tx: periodic` for a device with a command timeout.
sample_period: 1 min

run:
  duration: 900 min
  clock: simulated           # lockstep demo (needs `peer: lockstep-simulator` below); a real plant
                             # needs `clock: wall` and no `speed`
  speed: 0                   # as fast as the plant node answers
  out_dir: runs/can
  watchdog: [k]              # a stalled plant (k frozen) puts the loops in fail-safe

drivers:
  plant:
    type: can
    peer: lockstep-simulator  # behind it `edge sim serve --lockstep`, one sample per write: so the
                              # simulated clock may run it (a real device: delete this line)
    options:
      database: config/woodberry.dbc
      interface: remote      # python-can-remote client; the plant node runs the server
      channel: ws://127.0.0.1:5020/
      node: Controller       # checks that this controller only sends what the database says it sends
      tx: on_write           # one WB_Command per sample (lockstep advances on each)
      e2e:
        WB_Measurements: {counter: Alive, crc: CRC}
        WB_Disturbance: {counter: Alive, crc: CRC}
        WB_Setpoints: {counter: Alive, crc: CRC}
        WB_SetpointsNext: {counter: Alive, crc: CRC}
        WB_Status: {counter: Alive, crc: CRC}
        WB_Command: {counter: Alive, crc: CRC}
      # each read waits for the sample that answers this sample's command: K changed and
      # CmdAlive echoing WB_Command's alive counter (a late answer is UNCERTAIN: 'late sample')
      sync: {message: WB_Status, signal: K, echo: CmdAlive, timeout: 2 s}

# max_age 3 min: on the simulated clock a sample is 1 min, far longer than the 100 ms
# GenMsgCycleTime the default (3 cycles) would use.
tags:
  y1: {driver: plant, address: {message: WB_Measurements, signal: Y1}, unit: mol%, limits: [-20, 20], max_age: 3 min, description: overhead methanol}
  y2: {driver: plant, address: {message: WB_Measurements, signal: Y2}, unit: mol%, limits: [-20, 20], max_age: 3 min, description: bottoms methanol}
  d:  {driver: plant, address: {message: WB_Disturbance, signal: D}, unit: lb/min, max_age: 3 min, description: feed flow (measured)}
  r1: {driver: plant, address: {message: WB_Setpoints, signal: R1}, unit: mol%, max_age: 3 min}
  r2: {driver: plant, address: {message: WB_Setpoints, signal: R2}, unit: mol%, max_age: 3 min}
  r1_next: {driver: plant, address: {message: WB_SetpointsNext, signal: R1_Next}, unit: mol%, max_age: 3 min}
  r2_next: {driver: plant, address: {message: WB_SetpointsNext, signal: R2_Next}, unit: mol%, max_age: 3 min}
  # the plant's sample counter: unchanged for 3 min while the loops move their outputs is
  # UNCERTAIN, for 6 min BAD; as a run.watchdog tag its BAD fails safe every loop of `plant`
  k:  {driver: plant, address: {message: WB_Status, signal: K}, max_age: 3 min, frozen_after: 3 min, description: plant samples advanced}
  # readback: the value the bus last carried; another node sending WB_Command raises the alarm
  u1: {driver: plant, address: {message: WB_Command, signal: U1}, writable: true, readback: true, unit: lb/min, limits: [-1.9, 1.9], description: reflux}
  u2: {driver: plant, address: {message: WB_Command, signal: U2}, writable: true, readback: true, unit: lb/min, limits: [-1.7, 1.7], description: steam}

loops:
  - name: top
    pv: y1
    sp: r1
    sp_next: r1_next
    out: u1
    kc: 0.2
    ti: 4.44 min
    failsafe: {action: hold}
    # the readback is what the bus carried: nothing before this controller's first frame,
    # so at start the loop cannot learn what the node holds and starts from initial_output
    startup: {without_readback: initial_output}
  - name: bottom
    pv: y2
    sp: r2
    sp_next: r2_next
    out: u2
    kc: -0.04               # reverse acting: more steam lowers bottoms methanol
    ti: 2.67 min
    failsafe: {action: hold}
    # the readback is what the bus carried: nothing before this controller's first frame,
    # so at start the loop cannot learn what the node holds and starts from initial_output
    startup: {without_readback: initial_output}

disturbances: [d]
