# Ten minutes circling the default mission's room (#39): the map should grow with the area
# flown, not the hours. Twenty 30-second laps of an ellipse about the room's centre (semi-axes
# 2.0 x 1.4 m, facing the walls), each lap a little wider or narrower and higher or lower than
# the one before (radius +0.1 sin(1.3 lap) m, height 1.4 + 0.1 cos(0.9 lap) m), so no two laps
# see the same images. 10 keyframes a second (a 10 Hz camera, every frame a keyframe, which
# renders half the frames a 20 Hz camera would), no kidnaps.
# The report's map_growth_2_to_10_min is the keyframes stored at minute 10 over those at
# minute 2, minus one.
#
#   relocd sitl missions/circling.yaml --out build/sitl/circling
name: circling
camera_rate_hz: 10
scene:
  room_size_m: [8.0, 6.0, 3.0]
  seed: 1
  boxes: 3
  pillars: 2
render:
  seed: 3
  noise_std_dn: 1.5
  exposure_jitter: 0.05
replay:
  keyframe_every: 1
trajectory:
  waypoints:
    - {t_s: 0.00, position_m: [6.000, 3.000, 1.500], yaw_deg: 0}
    - {t_s: 3.75, position_m: [5.414, 3.990, 1.500], yaw_deg: 45}
    - {t_s: 7.50, position_m: [4.000, 4.400, 1.500], yaw_deg: 90}
    - {t_s: 11.25, position_m: [2.586, 3.990, 1.500], yaw_deg: 135}
    - {t_s: 15.00, position_m: [2.000, 3.000, 1.500], yaw_deg: 180}
    - {t_s: 18.75, position_m: [2.586, 2.010, 1.500], yaw_deg: 225}
    - {t_s: 22.50, position_m: [4.000, 1.600, 1.500], yaw_deg: 270}
    - {t_s: 26.25, position_m: [5.414, 2.010, 1.500], yaw_deg: 315}
    - {t_s: 30.00, position_m: [6.096, 3.000, 1.462], yaw_deg: 0}
    - {t_s: 33.75, position_m: [5.482, 4.058, 1.462], yaw_deg: 45}
    - {t_s: 37.50, position_m: [4.000, 4.496, 1.462], yaw_deg: 90}
    - {t_s: 41.25, position_m: [2.518, 4.058, 1.462], yaw_deg: 135}
    - {t_s: 45.00, position_m: [1.904, 3.000, 1.462], yaw_deg: 180}
    - {t_s: 48.75, position_m: [2.518, 1.942, 1.462], yaw_deg: 225}
    - {t_s: 52.50, position_m: [4.000, 1.504, 1.462], yaw_deg: 270}
    - {t_s: 56.25, position_m: [5.482, 1.942, 1.462], yaw_deg: 315}
    - {t_s: 60.00, position_m: [6.052, 3.000, 1.377], yaw_deg: 0}
    - {t_s: 63.75, position_m: [5.451, 4.026, 1.377], yaw_deg: 45}
    - {t_s: 67.50, position_m: [4.000, 4.452, 1.377], yaw_deg: 90}
    - {t_s: 71.25, position_m: [2.549, 4.026, 1.377], yaw_deg: 135}
    - {t_s: 75.00, position_m: [1.948, 3.000, 1.377], yaw_deg: 180}
    - {t_s: 78.75, position_m: [2.549, 1.974, 1.377], yaw_deg: 225}
    - {t_s: 82.50, position_m: [4.000, 1.548, 1.377], yaw_deg: 270}
    - {t_s: 86.25, position_m: [5.451, 1.974, 1.377], yaw_deg: 315}
    - {t_s: 90.00, position_m: [5.931, 3.000, 1.310], yaw_deg: 0}
    - {t_s: 93.75, position_m: [5.366, 3.941, 1.310], yaw_deg: 45}
    - {t_s: 97.50, position_m: [4.000, 4.331, 1.310], yaw_deg: 90}
    - {t_s: 101.25, position_m: [2.634, 3.941, 1.310], yaw_deg: 135}
    - {t_s: 105.00, position_m: [2.069, 3.000, 1.310], yaw_deg: 180}
    - {t_s: 108.75, position_m: [2.634, 2.059, 1.310], yaw_deg: 225}
    - {t_s: 112.50, position_m: [4.000, 1.669, 1.310], yaw_deg: 270}
    - {t_s: 116.25, position_m: [5.366, 2.059, 1.310], yaw_deg: 315}
    - {t_s: 120.00, position_m: [5.912, 3.000, 1.310], yaw_deg: 0}
    - {t_s: 123.75, position_m: [5.352, 3.927, 1.310], yaw_deg: 45}
    - {t_s: 127.50, position_m: [4.000, 4.312, 1.310], yaw_deg: 90}
    - {t_s: 131.25, position_m: [2.648, 3.927, 1.310], yaw_deg: 135}
    - {t_s: 135.00, position_m: [2.088, 3.000, 1.310], yaw_deg: 180}
    - {t_s: 138.75, position_m: [2.648, 2.073, 1.310], yaw_deg: 225}
    - {t_s: 142.50, position_m: [4.000, 1.688, 1.310], yaw_deg: 270}
    - {t_s: 146.25, position_m: [5.352, 2.073, 1.310], yaw_deg: 315}
    - {t_s: 150.00, position_m: [6.022, 3.000, 1.379], yaw_deg: 0}
    - {t_s: 153.75, position_m: [5.429, 4.005, 1.379], yaw_deg: 45}
    - {t_s: 157.50, position_m: [4.000, 4.422, 1.379], yaw_deg: 90}
    - {t_s: 161.25, position_m: [2.571, 4.005, 1.379], yaw_deg: 135}
    - {t_s: 165.00, position_m: [1.978, 3.000, 1.379], yaw_deg: 180}
    - {t_s: 168.75, position_m: [2.571, 1.995, 1.379], yaw_deg: 225}
    - {t_s: 172.50, position_m: [4.000, 1.578, 1.379], yaw_deg: 270}
    - {t_s: 176.25, position_m: [5.429, 1.995, 1.379], yaw_deg: 315}
    - {t_s: 180.00, position_m: [6.100, 3.000, 1.463], yaw_deg: 0}
    - {t_s: 183.75, position_m: [5.485, 4.061, 1.463], yaw_deg: 45}
    - {t_s: 187.50, position_m: [4.000, 4.500, 1.463], yaw_deg: 90}
    - {t_s: 191.25, position_m: [2.515, 4.061, 1.463], yaw_deg: 135}
    - {t_s: 195.00, position_m: [1.900, 3.000, 1.463], yaw_deg: 180}
    - {t_s: 198.75, position_m: [2.515, 1.939, 1.463], yaw_deg: 225}
    - {t_s: 202.50, position_m: [4.000, 1.500, 1.463], yaw_deg: 270}
    - {t_s: 206.25, position_m: [5.485, 1.939, 1.463], yaw_deg: 315}
    - {t_s: 210.00, position_m: [6.032, 3.000, 1.500], yaw_deg: 0}
    - {t_s: 213.75, position_m: [5.437, 4.013, 1.500], yaw_deg: 45}
    - {t_s: 217.50, position_m: [4.000, 4.432, 1.500], yaw_deg: 90}
    - {t_s: 221.25, position_m: [2.563, 4.013, 1.500], yaw_deg: 135}
    - {t_s: 225.00, position_m: [1.968, 3.000, 1.500], yaw_deg: 180}
    - {t_s: 228.75, position_m: [2.563, 1.987, 1.500], yaw_deg: 225}
    - {t_s: 232.50, position_m: [4.000, 1.568, 1.500], yaw_deg: 270}
    - {t_s: 236.25, position_m: [5.437, 1.987, 1.500], yaw_deg: 315}
    - {t_s: 240.00, position_m: [5.917, 3.000, 1.461], yaw_deg: 0}
    - {t_s: 243.75, position_m: [5.356, 3.931, 1.461], yaw_deg: 45}
    - {t_s: 247.50, position_m: [4.000, 4.317, 1.461], yaw_deg: 90}
    - {t_s: 251.25, position_m: [2.644, 3.931, 1.461], yaw_deg: 135}
    - {t_s: 255.00, position_m: [2.083, 3.000, 1.461], yaw_deg: 180}
    - {t_s: 258.75, position_m: [2.644, 2.069, 1.461], yaw_deg: 225}
    - {t_s: 262.50, position_m: [4.000, 1.683, 1.461], yaw_deg: 270}
    - {t_s: 266.25, position_m: [5.356, 2.069, 1.461], yaw_deg: 315}
    - {t_s: 270.00, position_m: [5.924, 3.000, 1.376], yaw_deg: 0}
    - {t_s: 273.75, position_m: [5.360, 3.936, 1.376], yaw_deg: 45}
    - {t_s: 277.50, position_m: [4.000, 4.324, 1.376], yaw_deg: 90}
    - {t_s: 281.25, position_m: [2.640, 3.936, 1.376], yaw_deg: 135}
    - {t_s: 285.00, position_m: [2.076, 3.000, 1.376], yaw_deg: 180}
    - {t_s: 288.75, position_m: [2.640, 2.064, 1.376], yaw_deg: 225}
    - {t_s: 292.50, position_m: [4.000, 1.676, 1.376], yaw_deg: 270}
    - {t_s: 296.25, position_m: [5.360, 2.064, 1.376], yaw_deg: 315}
    - {t_s: 300.00, position_m: [6.042, 3.000, 1.309], yaw_deg: 0}
    - {t_s: 303.75, position_m: [5.444, 4.020, 1.309], yaw_deg: 45}
    - {t_s: 307.50, position_m: [4.000, 4.442, 1.309], yaw_deg: 90}
    - {t_s: 311.25, position_m: [2.556, 4.020, 1.309], yaw_deg: 135}
    - {t_s: 315.00, position_m: [1.958, 3.000, 1.309], yaw_deg: 180}
    - {t_s: 318.75, position_m: [2.556, 1.980, 1.309], yaw_deg: 225}
    - {t_s: 322.50, position_m: [4.000, 1.558, 1.309], yaw_deg: 270}
    - {t_s: 326.25, position_m: [5.444, 1.980, 1.309], yaw_deg: 315}
    - {t_s: 330.00, position_m: [6.099, 3.000, 1.311], yaw_deg: 0}
    - {t_s: 333.75, position_m: [5.484, 4.060, 1.311], yaw_deg: 45}
    - {t_s: 337.50, position_m: [4.000, 4.499, 1.311], yaw_deg: 90}
    - {t_s: 341.25, position_m: [2.516, 4.060, 1.311], yaw_deg: 135}
    - {t_s: 345.00, position_m: [1.901, 3.000, 1.311], yaw_deg: 180}
    - {t_s: 348.75, position_m: [2.516, 1.940, 1.311], yaw_deg: 225}
    - {t_s: 352.50, position_m: [4.000, 1.501, 1.311], yaw_deg: 270}
    - {t_s: 356.25, position_m: [5.484, 1.940, 1.311], yaw_deg: 315}
    - {t_s: 360.00, position_m: [6.011, 3.000, 1.381], yaw_deg: 0}
    - {t_s: 363.75, position_m: [5.422, 3.998, 1.381], yaw_deg: 45}
    - {t_s: 367.50, position_m: [4.000, 4.411, 1.381], yaw_deg: 90}
    - {t_s: 371.25, position_m: [2.578, 3.998, 1.381], yaw_deg: 135}
    - {t_s: 375.00, position_m: [1.989, 3.000, 1.381], yaw_deg: 180}
    - {t_s: 378.75, position_m: [2.578, 2.002, 1.381], yaw_deg: 225}
    - {t_s: 382.50, position_m: [4.000, 1.589, 1.381], yaw_deg: 270}
    - {t_s: 386.25, position_m: [5.422, 2.002, 1.381], yaw_deg: 315}
    - {t_s: 390.00, position_m: [5.907, 3.000, 1.465], yaw_deg: 0}
    - {t_s: 393.75, position_m: [5.349, 3.924, 1.465], yaw_deg: 45}
    - {t_s: 397.50, position_m: [4.000, 4.307, 1.465], yaw_deg: 90}
    - {t_s: 401.25, position_m: [2.651, 3.924, 1.465], yaw_deg: 135}
    - {t_s: 405.00, position_m: [2.093, 3.000, 1.465], yaw_deg: 180}
    - {t_s: 408.75, position_m: [2.651, 2.076, 1.465], yaw_deg: 225}
    - {t_s: 412.50, position_m: [4.000, 1.693, 1.465], yaw_deg: 270}
    - {t_s: 416.25, position_m: [5.349, 2.076, 1.465], yaw_deg: 315}
    - {t_s: 420.00, position_m: [5.940, 3.000, 1.500], yaw_deg: 0}
    - {t_s: 423.75, position_m: [5.371, 3.947, 1.500], yaw_deg: 45}
    - {t_s: 427.50, position_m: [4.000, 4.340, 1.500], yaw_deg: 90}
    - {t_s: 431.25, position_m: [2.629, 3.947, 1.500], yaw_deg: 135}
    - {t_s: 435.00, position_m: [2.060, 3.000, 1.500], yaw_deg: 180}
    - {t_s: 438.75, position_m: [2.629, 2.053, 1.500], yaw_deg: 225}
    - {t_s: 442.50, position_m: [4.000, 1.660, 1.500], yaw_deg: 270}
    - {t_s: 446.25, position_m: [5.371, 2.053, 1.500], yaw_deg: 315}
    - {t_s: 450.00, position_m: [6.061, 3.000, 1.459], yaw_deg: 0}
    - {t_s: 453.75, position_m: [5.457, 4.033, 1.459], yaw_deg: 45}
    - {t_s: 457.50, position_m: [4.000, 4.461, 1.459], yaw_deg: 90}
    - {t_s: 461.25, position_m: [2.543, 4.033, 1.459], yaw_deg: 135}
    - {t_s: 465.00, position_m: [1.939, 3.000, 1.459], yaw_deg: 180}
    - {t_s: 468.75, position_m: [2.543, 1.967, 1.459], yaw_deg: 225}
    - {t_s: 472.50, position_m: [4.000, 1.539, 1.459], yaw_deg: 270}
    - {t_s: 476.25, position_m: [5.457, 1.967, 1.459], yaw_deg: 315}
    - {t_s: 480.00, position_m: [6.093, 3.000, 1.374], yaw_deg: 0}
    - {t_s: 483.75, position_m: [5.480, 4.056, 1.374], yaw_deg: 45}
    - {t_s: 487.50, position_m: [4.000, 4.493, 1.374], yaw_deg: 90}
    - {t_s: 491.25, position_m: [2.520, 4.056, 1.374], yaw_deg: 135}
    - {t_s: 495.00, position_m: [1.907, 3.000, 1.374], yaw_deg: 180}
    - {t_s: 498.75, position_m: [2.520, 1.944, 1.374], yaw_deg: 225}
    - {t_s: 502.50, position_m: [4.000, 1.507, 1.374], yaw_deg: 270}
    - {t_s: 506.25, position_m: [5.480, 1.944, 1.374], yaw_deg: 315}
    - {t_s: 510.00, position_m: [5.989, 3.000, 1.308], yaw_deg: 0}
    - {t_s: 513.75, position_m: [5.407, 3.982, 1.308], yaw_deg: 45}
    - {t_s: 517.50, position_m: [4.000, 4.389, 1.308], yaw_deg: 90}
    - {t_s: 521.25, position_m: [2.593, 3.982, 1.308], yaw_deg: 135}
    - {t_s: 525.00, position_m: [2.011, 3.000, 1.308], yaw_deg: 180}
    - {t_s: 528.75, position_m: [2.593, 2.018, 1.308], yaw_deg: 225}
    - {t_s: 532.50, position_m: [4.000, 1.611, 1.308], yaw_deg: 270}
    - {t_s: 536.25, position_m: [5.407, 2.018, 1.308], yaw_deg: 315}
    - {t_s: 540.00, position_m: [5.901, 3.000, 1.312], yaw_deg: 0}
    - {t_s: 543.75, position_m: [5.344, 3.920, 1.312], yaw_deg: 45}
    - {t_s: 547.50, position_m: [4.000, 4.301, 1.312], yaw_deg: 90}
    - {t_s: 551.25, position_m: [2.656, 3.920, 1.312], yaw_deg: 135}
    - {t_s: 555.00, position_m: [2.099, 3.000, 1.312], yaw_deg: 180}
    - {t_s: 558.75, position_m: [2.656, 2.080, 1.312], yaw_deg: 225}
    - {t_s: 562.50, position_m: [4.000, 1.699, 1.312], yaw_deg: 270}
    - {t_s: 566.25, position_m: [5.344, 2.080, 1.312], yaw_deg: 315}
    - {t_s: 570.00, position_m: [5.958, 3.000, 1.382], yaw_deg: 0}
    - {t_s: 573.75, position_m: [5.385, 3.960, 1.382], yaw_deg: 45}
    - {t_s: 577.50, position_m: [4.000, 4.358, 1.382], yaw_deg: 90}
    - {t_s: 581.25, position_m: [2.615, 3.960, 1.382], yaw_deg: 135}
    - {t_s: 585.00, position_m: [2.042, 3.000, 1.382], yaw_deg: 180}
    - {t_s: 588.75, position_m: [2.615, 2.040, 1.382], yaw_deg: 225}
    - {t_s: 592.50, position_m: [4.000, 1.642, 1.382], yaw_deg: 270}
    - {t_s: 596.25, position_m: [5.385, 2.040, 1.382], yaw_deg: 315}
    - {t_s: 600.00, position_m: [6.076, 3.000, 1.466], yaw_deg: 0}
