# Training data for `relocd model train` (see docs/training.md): one virtual room, two passes
# over the same places with a different height, offset and heading, no kidnaps, so that frames
# of one pass have same-place positives in the other. Rendered by model/train.py into
# build/train/scenes/ with `relocd sitl render`; train scene, seed 13.
name: train_seed13
camera_rate_hz: 10
scene:
  room_size_m: [8.0, 6.0, 3.0]
  seed: 13
  boxes: 4
  pillars: 1
render:
  seed: 13
  noise_std_dn: 1.5
  exposure_jitter: 0.05
trajectory:
  waypoints:
    # pass A: counter-clockwise loop, 1.2 m high, facing the nearest wall
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.2], yaw_deg: 180}
    - {t_s: 2.5, position_m: [2.0, 1.8, 1.2], yaw_deg: 225}
    - {t_s: 5.0, position_m: [4.0, 1.5, 1.2], yaw_deg: 270}
    - {t_s: 7.5, position_m: [6.0, 1.8, 1.2], yaw_deg: 315}
    - {t_s: 10.0, position_m: [6.0, 3.0, 1.2], yaw_deg: 0}
    - {t_s: 12.5, position_m: [6.0, 4.2, 1.2], yaw_deg: 45}
    - {t_s: 15.0, position_m: [4.0, 4.5, 1.2], yaw_deg: 90}
    - {t_s: 17.5, position_m: [2.0, 4.2, 1.2], yaw_deg: 135}
    - {t_s: 20.0, position_m: [2.0, 3.0, 1.2], yaw_deg: 180}
    # pass B: the same places clockwise, 0.5 m higher, 0.4-0.6 m nearer the centre, yaw +20 deg
    - {t_s: 22.0, position_m: [2.6, 3.3, 1.7], yaw_deg: 200}
    - {t_s: 24.5, position_m: [2.5, 4.0, 1.7], yaw_deg: 155}
    - {t_s: 27.0, position_m: [4.3, 4.0, 1.7], yaw_deg: 110}
    - {t_s: 29.5, position_m: [5.6, 3.8, 1.7], yaw_deg: 65}
    - {t_s: 32.0, position_m: [5.5, 2.8, 1.7], yaw_deg: 20}
    - {t_s: 34.5, position_m: [5.4, 2.1, 1.7], yaw_deg: -25}
    - {t_s: 37.0, position_m: [3.8, 2.0, 1.7], yaw_deg: -70}
    - {t_s: 39.5, position_m: [2.5, 2.2, 1.7], yaw_deg: -115}
    - {t_s: 42.0, position_m: [2.6, 3.3, 1.7], yaw_deg: -160}
