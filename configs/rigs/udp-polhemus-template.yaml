# TEMPLATE: a real rig. A Polhemus Viper relay streams poses, a pressure gateway drives the
# six regulators. Copy this file, then change every line marked CHANGE to match your lab.
# The wire format is described in docs/wire-format.md; try it first against the simulator
# (`scp serve --wire <this file>` speaks the same format) before connecting the arm.
#
# Safety: every command passes scp's guard (finite, within min/max, max <= hardware max)
# before it is sent, and the gateway must check its own limits too. On any fault, Ctrl-C,
# SIGTERM or exit scp sends zeros ("vent"). scp sends nothing while it only measures (that
# can last many seconds), so a gateway must not vent on command silence alone; it should
# vent on power-up, on its own faults, and on an explicit all-zero command.
schema: scp.rig/1
name: lab-arm-1                 # CHANGE: identity written into every artefact; a calibration
                                # only applies to a rig of the same name, actuators and sensors
kind: udp
actuators:
  names: [p1, p2, p3, p4, p5, p6]   # p1-p3 segment 1, p4-p6 segment 2, in gateway order
  segments: [[p1, p2, p3], [p4, p5, p6]]   # base first: the pcc model kind (scp identify --kind pcc) reads them
  min_kpa: 0
  max_kpa: 500                  # the method's cap (protects the DMSP-10 muscles)
  hardware_max_kpa: 600         # the regulators' full scale (0-10 V = 0-600 kPa)
sensors: [tip1, tip2]           # one receiver per segment tip; the last is the arm's tip
udp:
  # --- addresses: listeners bind to loopback unless you name an interface here.
  listen: 192.168.10.2:9871     # CHANGE: this PC's address on the lab network, and a port
  gateway: 192.168.10.20:9870   # CHANGE: the gateway (Simulink Real-Time target, MCU, DAQ)
  tracker_source: 192.168.10.30 # CHANGE: the relay PC; a bare address accepts any port,
                                # host:port accepts only that port. Other senders are ignored.
  reply_source: 192.168.10.20   # where acks come from (default: the gateway host:port); a
                                # Simulink UDP Send block replies from its own local port
  # --- clock: the relay's timestamps (time field 't') are the rig clock. If your relay
  # sends no time, drop 't' from pose.fields and use `clock: local` (arrival time).
  clock: source
  watchdog_s: 0.5               # no valid pose for this long (wall s): fault, vent, exit 1
  connect_timeout_s: 5.0
  max_age_s: 0.5
  # --- commands: without acks, scp assumes a command acts after command_latency_s and
  # sends every vent vent_repeats times (UDP may drop a datagram).
  ack: false                    # CHANGE to true if the gateway replies 'ack <seq>'
  ack_carries_rig_time: false   # the gateway's clock is not the tracker's
  ack_timeout_s: 0.1
  retries: 3
  command_latency_s: 0.02       # network + gateway; regulator dead time is part of the arm
  vent_repeats: 5
  pace: false                   # a real tracker does not wait for scp ('read <t>' lines are
                                # for scp serve: docs/wire-format.md, Pacing)
  pose:
    # The relay prints, per receiver and frame:  <id>,<time ms>,<x>,<y>,<z>,<az>,<el>,<roll>
    # e.g.  1,123456.000,12.345,-3.210,40.120,30.10,-1.20,0.50
    fields: [sensor, t, x, y, z, yaw, pitch, roll]   # Polhemus azimuth, elevation, roll
    separator: ","              # or "whitespace", ";", "\t"
    sensor_ids: {"1": tip1, "2": tip2}   # CHANGE: the Viper's receiver numbers
    position_unit: cm           # Viper default; mm | cm | m | in
    time_unit: ms               # s | ms | us
    angles: euler_deg           # or: quaternion (fields qw, qx, qy, qz instead of yaw...roll)
    max_abs_mm: 1500            # beyond the source's useful range: counted, dropped
    max_abs_deg: 360
    decimals: 3
  command:
    # scp sends: <seq> <p1> ... <p6>\n   e.g.  42 120.00 0.00 0.00 250.00 0.00 0.00
    separator: " "
    decimals: 2
    pressure_unit: kpa          # kpa | bar | mpa | psi (the gateway scales to 0-10 V)
    tolerance_kpa: 1.0          # a wire step (one unit of the last decimal) coarser than this
                                # is refused when the rig opens: bar needs 2 decimals, MPa 3
