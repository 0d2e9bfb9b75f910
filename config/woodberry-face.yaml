# The Wood & Berry column on the in-process simulator, as woodberry-sim.yaml, with the face
# on: the controller's own OPC UA server to the DCS (docs/FACE.md, "Step by step"). From the
# repository root (relative paths are taken from the working directory):
#
#   pip install -e ".[opcua]"
#   edge face adduser face-users.txt alice --role operator     # the password from a prompt
#   edge run config/woodberry-face.yaml                          # until Ctrl-C, one sample a second
#
# then connect a client to opc.tcp://127.0.0.1:4840/edge/face (Basic256Sha256 SignAndEncrypt,
# user alice), trusting its certificate once (docs/FACE.md, steps 4 and 5). Made on first use
# and not in git: face-users.txt (salted hashes), pki/face/ (the server's key and trust list),
# runs/face/ (trend, summary, audit.jsonl).
sample_period: 1 min

run:
  # no duration and scenario `none` below: the run goes on until stopped (Ctrl-C, SIGTERM),
  # as a controller beside a DCS does; the plant moves when an operator changes a setpoint
  clock: auto                # simulated: every driver is in-process
  speed: 60                  # one simulated minute a second: a client watches it live
  out_dir: runs/face
  audit_file: runs/face/audit.jsonl   # every operator command, face or not, one JSON line

drivers:
  plant:
    type: simulator
    options:
      plant:
        model: wood-berry
        noise_std: 0.0
        seed: 0
      scenario: none         # no setpoint or feed steps of its own: the operators steer it

tags:
  y1: {driver: plant, address: y1, unit: mol%, limits: [-20, 20], description: overhead methanol}
  y2: {driver: plant, address: y2, unit: mol%, limits: [-20, 20], description: bottoms methanol}
  d:  {driver: plant, address: d, unit: lb/min, description: feed flow (measured)}
  u1: {driver: plant, address: u1, writable: true, unit: lb/min, limits: [-1.9, 1.9], description: reflux}
  u2: {driver: plant, address: u2, writable: true, unit: lb/min, limits: [-1.7, 1.7], description: steam}

# local setpoints (constants): an operator writes Edge.Loops.<loop>.SP on the face (a setpoint
# that comes from a tag is not writable there)
loops:
  - name: top
    pv: y1
    sp: 0.0
    out: u1
    kc: 0.2
    ti: 4.44 min
    failsafe: {action: hold}
  - name: bottom
    pv: y2
    sp: 0.0
    out: u2
    kc: -0.04               # reverse acting: more steam lowers bottoms methanol
    ti: 2.67 min
    failsafe: {action: hold}

disturbances: [d]

face:
  host: 127.0.0.1            # loopback; another address needs allow_remote: true
  port: 4840
  # security: the default, the three secure policies with SignAndEncrypt (no `none`)
  pki: pki/face              # own/certs/face.der made on first start; trusted/, rejected/ beside
  users_file: face-users.txt # NAME:ROLE:scrypt hash per line, made by `edge face adduser`;
                             # roles viewer (read), operator (SP, MODE, OUT, DcsHeartbeat),
                             # engineer (also Kc, Ti, Td, learning)
  heartbeat:
    source: node             # the DCS writes a changing counter into Edge.Health.DcsHeartbeat
    # on the run's clock: at speed 60, 10 min are 10 s. Until a DCS writes it, the loops shed
    # 10 samples after the start (MAN, holding their outputs); its first change restores them
    shed_after: 10 min
  shed:
    top: {on_shed: hold, on_restore: auto}
    bottom: {on_shed: hold, on_restore: auto}
