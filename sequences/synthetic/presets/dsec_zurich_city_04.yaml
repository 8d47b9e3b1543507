# DSEC zurich_city_04 stereo event cameras (Prophesee Gen3.1, 640x480), copied from the official
# calibration calibration/cam_to_cam.yaml of zurich_city_04_a (identical for 04_c):
#   left  = intrinsics.cam0 (left event camera), right = intrinsics.cam3 (right event camera).
# T_left_right = inverse(T_30) with T_30 = T_32 @ T_21 @ T_10 (the Kalibr chain cam0 -> cam1 -> cam2 -> cam3),
# i.e. p_left = T_left_right @ p_right; its translation is the ~0.599 m baseline.
# virtual_P: the DSI pinhole of the MC-EMVS DSEC protocol, cv2.getOptimalNewCameraMatrix(K0, D0, (640, 480), 0),
# computed when the preset is loaded.
name: dsec_zurich_city_04
left:
  model: radtan
  resolution_wh: [640, 480]
  camera_matrix: [553.4686750102932, 553.3994078799127, 346.65339162053317, 216.52092103243012]  # fx, fy, cx, cy [px]
  distortion: [-0.09356476362537607, 0.19445779814646236, 7.642434980998821e-05, 0.0019563864604273664]  # k1, k2, p1, p2
right:
  model: radtan
  resolution_wh: [640, 480]
  camera_matrix: [552.1819422959984, 551.4454720096484, 336.87432177064744, 226.32630571403274]  # fx, fy, cx, cy [px]
  distortion: [-0.09493681546997375, 0.2021148065491477, 0.0005821287651820125, 0.0014552921745527136]  # k1, k2, p1, p2
T_left_right:
  - [0.9997593491748258, 0.0114447691932228, -0.018715261036100328, 0.5989529247844466]
  - [-0.011361845884949597, 0.9999251858525838, 0.00453113184196436, -0.0019130979620426637]
  - [0.018765718627917517, -0.004317401509758834, 0.9998145867352549, 0.00961550738043985]
  - [0.0, 0.0, 0.0, 1.0]
virtual_P: optimal_new_camera_matrix
