schema: scp.model/1
scp_version: 0.1.0
created: '2026-12-16T06:27:08+00:00'
made_from:
  dataset: {path: out/demo/dataset.parquet, sha256: c87163b8d587fd4d76cab778c72a2e7489a114b3495f57815f77f2c93a72ac95}
kind: basis
basis:
  degree: 2
  threshold: [80.0, 80.0, 80.0, 80.0, 80.0, 80.0]
  scale: [420.0, 420.0, 420.0, 420.0, 420.0, 420.0]
  features: [p1, p2, p3, p4, p5, p6, p1^2, p1*p2, p1*p3, p1*p4, p1*p5, p1*p6, p2^2, p2*p3, p2*p4, p2*p5,
    p2*p6, p3^2, p3*p4, p3*p5, p3*p6, p4^2, p4*p5, p4*p6, p5^2, p5*p6, p6^2]
inputs:
- {name: p1, unit: kPa, min: 0.0, max: 500.0}
- {name: p2, unit: kPa, min: 0.0, max: 500.0}
- {name: p3, unit: kPa, min: 0.0, max: 500.0}
- {name: p4, unit: kPa, min: 0.0, max: 500.0}
- {name: p5, unit: kPa, min: 0.0, max: 500.0}
- {name: p6, unit: kPa, min: 0.0, max: 500.0}
outputs:
- {name: x, unit: mm}
- {name: y, unit: mm}
- {name: z, unit: mm}
gain:
- [353.9517058890707, -177.07702354739675, -176.9764967319105, 60.34650184009103, -120.62757447510894,
  60.346595155825845, -24.27394343355136, -10.76103790468017, -10.732441554044899, -2.9956759341652357,
  -7.272447049115284, -2.9365272614981937, 11.727930811851484, 22.390159251715538, 1.7527571338560255,
  0.9104923269238936, 3.8439922206345045, 11.791807235439043, 3.8610593650119323, 0.9499499379788003,
  1.8213850112606875, -7.703188480581216, 3.155231236726703, -6.289237309939546, 15.334533724415001, 3.1485060778416947,
  -7.6691701843722]
- [-0.4036373540340902, -306.1964524676899, 306.48549760998117, -104.54822628667307, 0.10148618906644134,
  104.3409260860556, 0.2548399238923945, 18.166993066921528, -18.55891158610269, -0.6345186674994423,
  -0.1560949210000615, 0.8446865466898559, 21.142665572752293, 0.158321355853692, 2.1745926367140687,
  3.0107176442331522, 6.184555167323437, -21.126410212403545, -6.193420173521146, -2.8875592396153045,
  -2.301403270963591, 13.28678403538129, 5.484298082206375, 0.049391042938118204, -0.013825157182131448,
  -5.51177655544817, -13.233814555294007]
- [7.840617120059491, 7.606203730527277, 7.845755471238227, 8.588823974424233, 8.684716468415893, 8.701705247096438,
  76.24099889574441, -77.80045089410854, -77.81276493304338, 29.630825171430963, -59.291012148398316,
  29.640628215440646, 75.85359326181567, -76.95939899250259, 29.466743564789216, 29.607982538596975, -59.03444689973155,
  75.89686067683373, -59.035955904083615, 29.69561315966336, 29.457268247027883, 20.64911467212786, -21.893819338436998,
  -21.85034507158441, 20.63052711755982, -21.887211978838376, 20.617106902193242]
offset: [-0.031939129005615394, 0.03274443722172897, 7.183455779478947]
identification:
  method: ordinary least squares with an intercept on a degree-2 basis of effective pressures (Eq. 5 with
    phi(p) for p)
  condition: 33.5228251707738
  condition_scaled: 40.545398084806024
  residual_dof: 215
  folds: 5
  seed: 0
  basis_selection:
    requested: auto
    threshold: auto
    criterion: mean normalised cross-validated squared error over outputs
    candidates:
    - degree: 1
      threshold: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      cv_fit_percent: 41.44809078150128
    - degree: 1
      threshold: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
      cv_fit_percent: 41.64776182149625
    - degree: 1
      threshold: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
      cv_fit_percent: 41.84032277592087
    - degree: 1
      threshold: [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]
      cv_fit_percent: 42.02396769024565
    - degree: 1
      threshold: [40.0, 40.0, 40.0, 40.0, 40.0, 40.0]
      cv_fit_percent: 42.196626650295876
    - degree: 1
      threshold: [50.0, 50.0, 50.0, 50.0, 50.0, 50.0]
      cv_fit_percent: 42.35593391548614
    - degree: 1
      threshold: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
      cv_fit_percent: 42.4991938784907
    - degree: 1
      threshold: [70.0, 70.0, 70.0, 70.0, 70.0, 70.0]
      cv_fit_percent: 42.62334534170904
    - degree: 1
      threshold: [80.0, 80.0, 80.0, 80.0, 80.0, 80.0]
      cv_fit_percent: 42.72492490072507
    - degree: 1
      threshold: [90.0, 90.0, 90.0, 90.0, 90.0, 90.0]
      cv_fit_percent: 42.80003061596685
    - degree: 1
      threshold: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]
      cv_fit_percent: 42.844287650032186
    - degree: 1
      threshold: [110.0, 110.0, 110.0, 110.0, 110.0, 110.0]
      cv_fit_percent: 42.85281815984992
    - degree: 1
      threshold: [120.0, 120.0, 120.0, 120.0, 120.0, 120.0]
      cv_fit_percent: 42.82021846211281
    - degree: 1
      threshold: [130.0, 130.0, 130.0, 130.0, 130.0, 130.0]
      cv_fit_percent: 42.740547325481785
    - degree: 1
      threshold: [140.0, 140.0, 140.0, 140.0, 140.0, 140.0]
      cv_fit_percent: 42.60733015085639
    - degree: 1
      threshold: [150.0, 150.0, 150.0, 150.0, 150.0, 150.0]
      cv_fit_percent: 42.413584718604326
    - degree: 2
      threshold: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      cv_fit_percent: 89.91409291130267
    - degree: 2
      threshold: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
      cv_fit_percent: 90.61562255882318
    - degree: 2
      threshold: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
      cv_fit_percent: 91.30688648428614
    - degree: 2
      threshold: [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]
      cv_fit_percent: 91.97240129179897
    - degree: 2
      threshold: [40.0, 40.0, 40.0, 40.0, 40.0, 40.0]
      cv_fit_percent: 92.58951498174348
    - degree: 2
      threshold: [50.0, 50.0, 50.0, 50.0, 50.0, 50.0]
      cv_fit_percent: 93.12605707539012
    - degree: 2
      threshold: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
      cv_fit_percent: 93.53899109103413
    - degree: 2
      threshold: [70.0, 70.0, 70.0, 70.0, 70.0, 70.0]
      cv_fit_percent: 93.77689282551101
    - degree: 2
      threshold: [80.0, 80.0, 80.0, 80.0, 80.0, 80.0]
      cv_fit_percent: 93.78958416567606
    - degree: 2
      threshold: [90.0, 90.0, 90.0, 90.0, 90.0, 90.0]
      cv_fit_percent: 93.54357858455083
    - degree: 2
      threshold: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]
      cv_fit_percent: 93.03321509548212
    - degree: 2
      threshold: [110.0, 110.0, 110.0, 110.0, 110.0, 110.0]
      cv_fit_percent: 92.2778535962438
    - degree: 2
      threshold: [120.0, 120.0, 120.0, 120.0, 120.0, 120.0]
      cv_fit_percent: 91.3090024942437
    - degree: 2
      threshold: [130.0, 130.0, 130.0, 130.0, 130.0, 130.0]
      cv_fit_percent: 90.15846096930726
    - degree: 2
      threshold: [140.0, 140.0, 140.0, 140.0, 140.0, 140.0]
      cv_fit_percent: 88.85260678157553
    - degree: 2
      threshold: [150.0, 150.0, 150.0, 150.0, 150.0, 150.0]
      cv_fit_percent: 87.41144027780761
    - degree: 3
      threshold: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [40.0, 40.0, 40.0, 40.0, 40.0, 40.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [50.0, 50.0, 50.0, 50.0, 50.0, 50.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [70.0, 70.0, 70.0, 70.0, 70.0, 70.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [80.0, 80.0, 80.0, 80.0, 80.0, 80.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [90.0, 90.0, 90.0, 90.0, 90.0, 90.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [110.0, 110.0, 110.0, 110.0, 110.0, 110.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [120.0, 120.0, 120.0, 120.0, 120.0, 120.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [130.0, 130.0, 130.0, 130.0, 130.0, 130.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [140.0, 140.0, 140.0, 140.0, 140.0, 140.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
    - degree: 3
      threshold: [150.0, 150.0, 150.0, 150.0, 150.0, 150.0]
      cv_fit_percent: null
      skipped: not identifiable from these configurations (rank-deficient features)
metrics:
  x:
    unit: mm
    fit_percent: 96.11898914311186
    rmse: 6.445909324538268
    max_abs_error: 27.18297392843141
    r_squared: 0.9984937754728717
    cv_rmse: 7.382170185710677
    cv_fit_percent: 95.55527681267975
    gain_stderr: [4.968416118867477, 4.9684161188674825, 4.968416118867479, 4.968416118867482, 4.968416118867483,
      4.968416118867487, 3.893957758756622, 2.6061264233705517, 2.60612642337055, 2.606126423370553, 2.606126423370552,
      2.6061264233705534, 3.893957758756628, 2.606126423370552, 2.6061264233705526, 2.6061264233705517,
      2.606126423370553, 3.893957758756626, 2.6061264233705512, 2.606126423370553, 2.606126423370552,
      3.8939577587566263, 2.6061264233705526, 2.606126423370553, 3.8939577587566276, 2.606126423370552,
      3.893957758756628]
    offset_stderr: 2.7221663523888813
  y:
    unit: mm
    fit_percent: 96.1364879098562
    rmse: 6.4126432054972495
    max_abs_error: 23.610267769679922
    r_squared: 0.9985073274329312
    cv_rmse: 7.501219764845843
    cv_fit_percent: 95.48063843198645
    gain_stderr: [4.942775062852869, 4.942775062852874, 4.942775062852871, 4.942775062852873, 4.942775062852875,
      4.942775062852878, 3.8738617791482235, 2.5926766977428946, 2.592676697742893, 2.5926766977428963,
      2.592676697742895, 2.5926766977428968, 3.8738617791482297, 2.592676697742895, 2.5926766977428954,
      2.5926766977428946, 2.5926766977428963, 3.8738617791482275, 2.592676697742894, 2.5926766977428963,
      2.592676697742895, 3.873861779148228, 2.5926766977428954, 2.592676697742896, 3.8738617791482293,
      2.592676697742895, 3.87386177914823]
    offset_stderr: 2.7081177666318177
  z:
    unit: mm
    fit_percent: 92.50521259691865
    rmse: 2.7878671079306496
    max_abs_error: 7.406903211627309
    r_squared: 0.9943828161782613
    cv_rmse: 3.232701433829341
    cv_fit_percent: 91.30933826965261
    gain_stderr: [2.1488487006129717, 2.148848700612974, 2.1488487006129726, 2.148848700612974, 2.1488487006129744,
      2.148848700612976, 1.6841435721075027, 1.127154256912255, 1.1271542569122543, 1.127154256912256,
      1.1271542569122552, 1.127154256912256, 1.684143572107505, 1.1271542569122552, 1.1271542569122555,
      1.127154256912255, 1.127154256912256, 1.6841435721075044, 1.1271542569122548, 1.127154256912256,
      1.1271542569122552, 1.6841435721075044, 1.1271542569122555, 1.1271542569122557, 1.684143572107505,
      1.1271542569122552, 1.6841435721075053]
    offset_stderr: 1.17734173008773
position_error:
  unit: mm
  fit: {median: 7.942233333795677, mean: 8.288726553795978, rms: 9.510202043734983, p95: 14.874227838598772,
    max: 28.175695855754633}
  cross_validated: {median: 8.983688724342874, mean: 9.499914929854164, rms: 11.009772621248443, p95: 18.106307063527105,
    max: 34.8373697251673}
data:
  dataset: {path: out/demo/dataset.parquet, sha256: c87163b8d587fd4d76cab778c72a2e7489a114b3495f57815f77f2c93a72ac95}
  n_configurations: 243
  excluded_configurations: 0
  distinct_configurations: 243
  inputs:
  - {name: p1, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  - {name: p2, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  - {name: p3, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  - {name: p4, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  - {name: p5, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  - {name: p6, unit: kPa, min: 0.0, max: 500.0, data_min: 0.0, data_max: 500.0, distinct_values: 3}
  rig:
    name: sim-default
    kind: sim
    actuators: [p1, p2, p3, p4, p5, p6]
    sensors: [tip1, tip2]
  tip_sensor: tip2
warnings: []
