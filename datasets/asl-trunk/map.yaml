schema: scp.import-map/1
description: >-
  ASL trunk steady-state equilibria (StanfordASL/trunk-stack): six motor commands u1..u6
  (percent output, -1..1 in the source, written as -100..100 pct) to the positions of the
  three tracked disks (metres in the source, written in mm). Disk 3 is the tip; y is vertical.
inputs:
  - {column: u1, name: u1, unit: pct, scale: 100, min: -100, max: 100}
  - {column: u2, name: u2, unit: pct, scale: 100, min: -100, max: 100}
  - {column: u3, name: u3, unit: pct, scale: 100, min: -100, max: 100}
  - {column: u4, name: u4, unit: pct, scale: 100, min: -100, max: 100}
  - {column: u5, name: u5, unit: pct, scale: 100, min: -100, max: 100}
  - {column: u6, name: u6, unit: pct, scale: 100, min: -100, max: 100}
outputs:
  - {column: x3, name: x, unit: mm, scale: 1000}
  - {column: y3, name: y, unit: mm, scale: 1000}
  - {column: z3, name: z, unit: mm, scale: 1000}
sensors:
  disk1:
    - {column: x1, name: x, unit: mm, scale: 1000}
    - {column: y1, name: y, unit: mm, scale: 1000}
    - {column: z1, name: z, unit: mm, scale: 1000}
  disk2:
    - {column: x2, name: x, unit: mm, scale: 1000}
    - {column: y2, name: y, unit: mm, scale: 1000}
    - {column: z2, name: z, unit: mm, scale: 1000}
  disk3:
    - {column: x3, name: x, unit: mm, scale: 1000}
    - {column: y3, name: y, unit: mm, scale: 1000}
    - {column: z3, name: z, unit: mm, scale: 1000}
keep: {set: source_set, ID: source_id}
tip_sensor: disk3
rig: {name: asl-trunk, kind: tendon-driven soft trunk, actuators: 6, source: 'StanfordASL/trunk-stack@8b4b9234b287a0403d1844821bfad79e36e1f66f'}
on_missing: error
