# The simulated rig served over UDP on this machine: rehearse a whole experiment through the
# real-rig path, sockets and all (docs/wire-format.md).
#
#   terminal 1:  scp serve --rig configs/rigs/sim.yaml --listen 127.0.0.1:9870 \
#                          --send-to 127.0.0.1:9871 [--speed 10]
#   terminal 2:  scp calibrate --rig configs/rigs/udp-loopback.yaml -o cal.yaml   (and so on)
#
# Clock: the served simulator writes its own (virtual) time into every pose line, and this
# rig uses those times as its clock (clock: source). So it reads a server running at any
# --speed correctly: settling windows, transients and timestamps are in rig seconds, while
# the watchdog and the ack timeouts are wall-clock seconds. The gateway's ack carries the
# rig time at which the command took effect, so frames older than a command are never used.
# At --speed N one rig second is 1/N s of wall; with pace: true the server waits for this
# reader, so even --speed fast on a busy machine loses no pose to a stalled process.
schema: scp.rig/1
name: udp-loopback
kind: udp
actuators:
  names: [p1, p2, p3, p4, p5, p6]
  segments: [[p1, p2, p3], [p4, p5, p6]]   # base first (the pcc model kind reads them)
  min_kpa: 0
  max_kpa: 500                  # scp's guard refuses anything above this before sending
  hardware_max_kpa: 600
sensors: [tip1, tip2]           # the last sensor is the manipulator tip
udp:
  listen: 127.0.0.1:9871        # poses and acks arrive here (loopback only)
  gateway: 127.0.0.1:9870       # scp serve --listen; commands go here, replies come from here
  tracker_source: 127.0.0.1:9870  # scp serve sends poses from its --listen port
  clock: source                 # rig time = the 't' field of the pose lines
  watchdog_s: 1.0               # wall seconds without a valid pose: fault, vent, exit 1
  connect_timeout_s: 5.0        # wall seconds to wait for the first pose when opening
  max_age_s: 0.5                # frames that waited longer than this in the buffer are stale
  ack: true                     # wait for 'ack <seq> <t>' after each command ...
  ack_carries_rig_time: true    # ... whose <t> is on the tracker clock
  ack_timeout_s: 0.25           # wall seconds per try
  retries: 3                    # re-sends (same sequence number) before a fault
  vent_repeats: 5
  pace: true                    # say how far each read goes ('read <t>'): scp serve never
                                # streams more than 2 rig s ahead of this reader, so a busy
                                # machine slows the rehearsal instead of losing poses
  pose:                         # tip1,12.340000,120.512,-0.204,150.006,0.013,-0.052,0.031
    fields: [sensor, t, x, y, z, roll, pitch, yaw]
    separator: ","
    sensor_ids: {tip1: tip1, tip2: tip2}
    position_unit: mm
    angles: euler_deg           # roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll)
    time_unit: s
    max_abs_mm: 5000            # readings beyond this are counted out of range and dropped
    max_abs_deg: 360
  command:                      # 42 120.00 0.00 0.00 250.00 0.00 0.00
    separator: " "
    decimals: 2
    pressure_unit: kpa
