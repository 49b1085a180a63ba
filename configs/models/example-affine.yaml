# EXAMPLE model, hand-written for the README and tests: it is not identified from
# data. A real model comes from `scp identify`. Gains in mm/kPa, offset in mm.
schema: scp.model/1
kind: affine
inputs:
  - {name: p1, unit: kPa, min: 0, max: 500}
  - {name: p2, unit: kPa, min: 0, max: 500}
  - {name: p3, unit: kPa, min: 0, max: 500}
  - {name: p4, unit: kPa, min: 0, max: 500}
  - {name: p5, unit: kPa, min: 0, max: 500}
  - {name: p6, unit: kPa, min: 0, max: 500}
outputs:
  - {name: x, unit: mm}
  - {name: y, unit: mm}
  - {name: z, unit: mm}
gain:
  - [-0.3, 0.15, 0.15, -0.45, 0.225, 0.225]
  - [-0, -0.2598, 0.2598, -0, -0.3897, 0.3897]
  - [-0.04, -0.04, -0.04, -0.05, -0.05, -0.05]
offset: [0.0, 0.0, 0.0]
note: example model (hand-written), not identified from data
