# EuRoC V1_01_easy (144 s) replayed through relocd with three scripted kidnaps.
# The images and ground truth are the recorded ones: fetch them first with
#   sitl/fetch_euroc.sh V1_01_easy
# then run: relocd sitl missions/euroc_v1_01.yaml --out build/sitl/euroc_v1_01
# The VIO is simulated from the ground truth with the default drift (about 1 % of distance);
# to replay a recorded estimate instead, set vio.recorded to a TUM file of it.
name: euroc_v1_01
camera_rate_hz: 20
dataset: ../datasets/euroc/V1_01_easy
replay:
  keyframe_every: 5
kidnaps:
  - {start_s: 40.0, end_s: 42.0}
  - {start_s: 80.0, end_s: 82.0}
  - {start_s: 115.0, end_s: 117.0}
