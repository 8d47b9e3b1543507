# MVSEC indoor_flying1 (the paper's MVSEC protocol: 346 x 260 x 100 DSIs, 1-6.5 m, 1 s windows every
# 0.05 s). Give the data root (or set $MVSEC_ROOT); --weights takes an MVSEC checkpoint pair, e.g. the
# official fold that held indoor_flying1 out.
sequence: indoor_flying1
mode: reprojection
map-source: derdnet
filter: orig
num-planes: 100
alignment: se3
