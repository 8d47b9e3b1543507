# The paper's noisy-pose "Reprojection" rows on DSEC zurich_city_04a: the DSIs rebuilt with ES-PTAM's
# published estimate instead of tracking, depth against the ground-truth-pose run.
#   slam-run --config configs/run/zurich_city_04a_es_ptam_poses.yaml --data-root /data/dsec \
#            --poses .../lidar_imu_odometry_pose.bag \
#            --map-poses ../shared/reference/dsec/es-ptam/zurich_city_04_a/stamped_traj_estimate.txt
sequence: zurich_city_04a
mode: reprojection
map-source: derdnet
filter: orig
num-planes: 100
alignment: se3
