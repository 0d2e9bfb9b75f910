# The same Wood & Berry controller as woodberry-sim.yaml, with every signal through
# OPC UA, secure by default (Basic256Sha256 + SignAndEncrypt). The nodes are the ones
# `edge sim serve --protocol opcua` serves (docs/OPCUA.md): object WoodBerry in the
# namespace urn:edge-controller:sim:woodberry, addressed by URI, not by index.
# Two terminals (the trust exchange once, see docs/OPCUA.md "Security setup"):
#
#   edge certs create                      # pki/own/certs/edge-controller.der
#   edge sim serve --protocol opcua --port 4840 --config config/woodberry-sim.yaml --lockstep
#   cp pki-sim/own/certs/server.der pki/trusted/certs/          # we trust the server
#   cp pki/own/certs/edge-controller.der pki-sim/trusted/certs/ # the server trusts us
#   edge run config/woodberry-opcua.yaml
#
# With --lockstep the plant advances one sample each time this controller has written
# U1 and U2, and `input: read` reads right after, so the run is deterministic and gives
# exactly the in-process ISE. Against a real server: set the endpoint, `clock: wall`
# (and delete `speed` and `peer: lockstep-simulator`), the NodeIds of its address space,
# and leave `input` at its default (subscription).
sample_period: 1 min

run:
  duration: 900 min
  clock: simulated           # lockstep demo (needs `peer: lockstep-simulator` below); a real plant
                             # needs `clock: wall` and no `speed`
  speed: 0                   # as fast as the lockstep server answers (60: one sample per second)
  out_dir: runs/opcua
  watchdog: [k]              # a stalled plant (k frozen) puts the loops in fail-safe

drivers:
  plant:
    type: opcua
    peer: lockstep-simulator  # behind it `edge sim serve --lockstep`, one sample per write: so the
                              # simulated clock may run it (a real device: delete this line)
    options:
      endpoint: opc.tcp://127.0.0.1:4840/edge/woodberry
      security: Basic256Sha256,SignAndEncrypt   # the default; `none` must be written out
      pki: pki                # own/, trusted/, issuers/, rejected/ (created on first use)
      input: read             # lockstep demo; default `subscription` (monitored items, queue 1)
      timeout: 1 s            # one Read or Write request
      keepalive: 2 s          # session keep-alive probe and subscription keep-alive
      reconnect_min: 0.5 s    # backoff after a lost session: doubling, with jitter
      reconnect_max: 30 s

tags:
  y1: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.Y1", unit: mol%, limits: [-20, 20], max_age: 3 min, description: overhead methanol}
  y2: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.Y2", unit: mol%, limits: [-20, 20], max_age: 3 min, description: bottoms methanol}
  d:  {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.D", unit: lb/min, max_age: 3 min, description: feed flow (measured)}
  r1: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.R1", unit: mol%}
  r2: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.R2", unit: mol%}
  r1_next: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.R1Next", unit: mol%}
  r2_next: {driver: plant, address: {path: WoodBerry/R2Next, namespace: "urn:edge-controller:sim:woodberry"}, unit: mol%}
  # the plant's sample counter: unchanged for 3 min while the loops move their outputs is
  # UNCERTAIN, for 6 min BAD; as a run.watchdog tag its BAD fails safe every loop of `plant`
  k:  {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.K", frozen_after: 3 min, description: plant samples advanced}
  u1: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.U1", writable: true, readback: true, unit: lb/min, limits: [-1.9, 1.9], description: reflux}
  u2: {driver: plant, address: "nsu=urn:edge-controller:sim:woodberry;s=WoodBerry.U2", writable: true, readback: true, unit: lb/min, limits: [-1.7, 1.7], description: steam}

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
