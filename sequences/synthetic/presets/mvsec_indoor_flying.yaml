# MVSEC indoor_flying stereo DAVIS346 (346x260), copied from the official Kalibr calibration
# camchain-imucam-indoor_flying.yaml: left = cam0, right = cam1, equidistant (OpenCV fisheye) model.
# T_left_right = inverse(cam1.T_cn_cnm1) (T_cn_cnm1 maps left-camera points to the right camera),
# i.e. p_left = T_left_right @ p_right; baseline 0.0999 m.
# virtual_P: the left projection_matrix[:3, :3] (f = 199.653), the undistorted pinhole MC-EMVS and
# DERD-Net use for MVSEC (R_rect ignored).
name: mvsec_indoor_flying
left:
  model: equidistant
  resolution_wh: [346, 260]
  camera_matrix: [226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847]  # fx, fy, cx, cy [px]
  distortion: [-0.048031442223833355, 0.011330957517194437, -0.055378166304281135, 0.021500973881459395]  # k1, k2, k3, k4
right:
  model: equidistant
  resolution_wh: [346, 260]
  camera_matrix: [226.0181418548734, 225.7869434267677, 174.5433576736815, 124.21627572590607]  # fx, fy, cx, cy [px]
  distortion: [-0.04846669832871334, 0.010092844338123635, -0.04293073765014637, 0.005194706897326005]  # k1, k2, k3, k4
T_left_right:
  - [0.9999285439274155, -0.011042817783611242, 0.004578560319692379, 0.09986989405286896]
  - [0.011088072985503091, 0.9998887260774689, -0.009979483987103537, 0.0015001739122685422]
  - [-0.0044678492220820015, 0.010029538303364656, 0.99993972152563, -0.00044420415923128865]
  - [0.0, 0.0, 0.0, 1.0]
virtual_P:
  - [199.6530123165822, 0.0, 177.43276376280926]
  - [0.0, 199.6530123165822, 126.81215684365904]
  - [0.0, 0.0, 1.0]
