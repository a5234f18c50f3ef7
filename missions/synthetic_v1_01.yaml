# EuRoC V1_01's ground-truth flight (143 s) flown inside the rendered room, with three kidnaps:
# real drone motion (fast turns, height changes) over synthetic images with exact ground truth.
# The trajectory file is the 20 Hz TUM ground truth of the sequence; this path is where the
# project's test data lies beside the checkout (../shared), point it at your own copy otherwise
# (for example one converted from the EuRoC download of sitl/fetch_euroc.sh).
name: synthetic_v1_01
camera_rate_hz: 20
scene:
  room_size_m: [8.0, 8.0, 3.0]
  seed: 2
  boxes: 3
  pillars: 2
render:
  seed: 2
trajectory:
  euroc_groundtruth:
    file: ../../shared/data/euroc/groundtruth_20hz/V1_01_easy.tum
    # V1_01 spans x -2.3..2.1, y -2.5..3.3, z 0.9..1.9 m: centred in the room.
    offset_m: [4.0, 3.6, 0.3]
kidnaps:
  - {start_s: 40.0, end_s: 42.0}
  - {start_s: 80.0, end_s: 82.0}
  - {start_s: 115.0, end_s: 117.0}
