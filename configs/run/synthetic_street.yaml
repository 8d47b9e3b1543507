# The embedded default (what `slam-run` with no arguments does): the paper's reprojection experiment
# on the held-out synthetic DSEC-like street with the shipped stereo DERD-Net weights.
sequence: synthetic_street
mode: reprojection
map-source: derdnet
filter: orig
monocular: false
num-planes: 100
weights: null          # the shipped synthetic weights
alignment: se3
