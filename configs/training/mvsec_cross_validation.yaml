# The paper's MVSEC protocol: three-fold cross-validation over indoor_flying1/2/3 (train on two,
# test on the third). Folds are named after the TEST sequence, as the official checkpoints'
# folders (models/mvsec/indoor_flyingK/ was trained on the other two). Needs $MVSEC_ROOT.
name: mvsec_cross_validation
description: >-
  MVSEC indoor_flying three-fold cross-validation (1-6.5 m, D = 100, 1 s windows every 0.05 s,
  reference view in the middle); max_confidence as in the MC-EMVS / DERD-Net configs.
member: both
data:
  monocular: false        # the official MVSEC weights are stereo and multi-pixel only
  multipixel: false
  filter: orig            # 5 / -14 (the notebook default; --filter denser: 9 / -10)
  num_planes: 100
  radius: 3
  depth_range_m: [1.0, 6.5]
training:
  epochs: 3
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  seed: 0
  val_every: 10
folds:
  indoor_flying1:
    train:
      - {name: indoor_flying2, max_confidence: 78.0}
      - {name: indoor_flying3, max_confidence: 78.8}
    test:
      - {name: indoor_flying1, max_confidence: 57.7}
  indoor_flying2:
    train:
      - {name: indoor_flying1, max_confidence: 57.7}
      - {name: indoor_flying3, max_confidence: 78.8}
    test:
      - {name: indoor_flying2, max_confidence: 78.0}
  indoor_flying3:
    train:
      - {name: indoor_flying1, max_confidence: 57.7}
      - {name: indoor_flying2, max_confidence: 78.0}
    test:
      - {name: indoor_flying3, max_confidence: 78.8}
