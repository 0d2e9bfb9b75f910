# The Wood-Berry column on the in-process simulator, published as a Sparkplug B edge node
# to a local MQTT broker (docs/SPARKPLUG.md). Try it (README, "Sparkplug B"):
#   mosquitto -p 1883 &                       # Debian's broker, 127.0.0.1
#   mosquitto_sub -h 127.0.0.1 -p 1883 -t 'spBv1.0/#' -v &   # see the topics arrive
#   edge run config/woodberry-sparkplug.yaml --duration "60 min"
sample_period: 1 min

run:
  duration: 900 min          # one pass of the training pattern below
  clock: auto                # simulated: every driver is in-process
  out_dir: runs/latest       # trend.csv, trend.png, summary.json
  speed: 60                  # one simulated minute per second: a host sees it live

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

sparkplug:
  host: 127.0.0.1
  port: 1883
  group_id: plant
  edge_node_id: woodberry-edge
  device_id: column          # the unit: one controller, one device
  # primary_host: scada      # hold data until spBv1.0/STATE/scada says online
  deadband: 0.0              # default for numeric metrics (absolute, in their units)
  deadbands: {y1: 0.001, y2: 0.001}   # per tag (its PV / SP / OUT metrics) or per metric name
  commands: [Loops/top/MODE, Loops/bottom/MODE]   # DCMD writes allowed; none by default
  buffer: {max_messages: 10000, max_age: 1 h}     # store-and-forward while the broker is away
  # username: edge1
  # password_file: /etc/edge/mqtt-password
  # tls: {ca_file: /etc/edge/broker-ca.pem}
