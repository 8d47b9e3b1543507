# DSEC zurich_city_04a as in the DERD-Net paper: 0.2 s windows at 10 Hz, 4-50 m, D = 100, the left
# event camera as reference view, harmonic-mean fusion, F_orig (C = -4); these come with the
# sequence's DSEC protocol. Give the data root (or set $DSEC_ROOT) and the LiDAR-IMU odometry poses:
#   slam-run --config configs/run/zurich_city_04a.yaml --data-root /data/dsec \
#            --poses /data/dsec/zurich_city_04_a/lidar_imu_odometry_pose.bag
# The paper's DSEC weights are the official checkpoints (--weights EVEN ODD); the shipped ones are
# trained on synthetic streets only.
sequence: zurich_city_04a
mode: reprojection
map-source: derdnet
filter: orig
monocular: false
num-planes: 100
alignment: se3
