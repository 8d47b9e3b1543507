# The paper's DSEC protocol: zurich_city_04a split at DSI index 174 (DERD-Net's middle_idx).
# dsec_half1 tests on DSIs 0..173 and trains on 174..end ("trained_on_second_half"); dsec_half2 the
# reverse. Needs $DSEC_ROOT (or --data-root) and the LiDAR-IMU odometry poses.
name: dsec_half_split
description: >-
  DSEC zurich_city_04a half split (4-50 m, D = 100, 0.2 s windows every 0.1 s, reference view at the
  window end, max_confidence 468 as the MC-EMVS cfg).
member: both
data:
  monocular: false
  multipixel: false
  filter: orig            # 5 / -4 (the notebook default; --filter denser: 9 / -2)
  max_confidence: 468.0
  num_planes: 100
  radius: 3
  depth_range_m: [4.0, 50.0]
training:
  epochs: 3
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  seed: 0
  val_every: 10
folds:
  dsec_half1:
    train: [{name: zurich_city_04a, dsi_range: [174, null]}]
    test: [{name: zurich_city_04a, dsi_range: [0, 174]}]
  dsec_half2:
    train: [{name: zurich_city_04a, dsi_range: [0, 174]}]
    test: [{name: zurich_city_04a, dsi_range: [174, null]}]
