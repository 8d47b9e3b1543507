# DERD-Net on the synthetic DSEC-like street (zurich_city_04 stereo calibration, 4-50 m, D = 100,
# 0.2 s windows every 0.1 s): train on the three training drives, test on synthetic_street, which
# training never reads. The shipped weights come from this preset with cosine learning rates and
# twelve layouts (the exact commands are in mapping/derdnet/shipped.py).
name: synthetic_street
description: >-
  Train on synthetic_street_train1..3 (other seeds: other street layouts and drives), test on the
  held-out synthetic_street; even/odd ensemble members; the paper's optimisation settings.
member: both
data:
  monocular: false
  multipixel: false
  # F_denser (9 / -2): the paper's hyperparameter table lists it, and its pixels include most of
  # F_orig's, so the weights see both pixel sets they are evaluated on (the notebook default is orig).
  # Measured: the shipped command with --filter orig gives, in the default slam-run, F_orig 2.61 m and
  # F_denser 3.53 m, against 2.57 / 3.01 m when trained on F_denser pixels (both for 12 epochs)
  filter: denser
  max_confidence: 0.0     # each DSI's own maximum: the simulator's ray densities have no measured pin
  num_planes: 100
  radius: 3
  depth_range_m: null     # the DSEC protocol's 4-50 m
  # a full-resolution (640x480) street DSI has ~12.5k F_denser pixels with ground truth (~4.8k F_orig);
  # 1000 per DSI keep ~98k samples (1.9 GB) per 10 s drive, ~130k per member and epoch over the
  # three drives, about the reference's 60k-120k
  max_samples_per_dsi: 1000
  sample_seed: 0
training:
  epochs: 3
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  seed: 0
  val_every: 10           # every 10th DSI of a member validates it and picks the kept epoch
folds:
  synthetic_street:
    train: [synthetic_street_train1, synthetic_street_train2, synthetic_street_train3]
    test: [synthetic_street]
