# EuRoC MH_01_easy (182 s) replayed through relocd with three scripted kidnaps.
# The images and ground truth are the recorded ones: fetch them first with
#   sitl/fetch_euroc.sh MH_01_easy
# then run: relocd sitl missions/euroc_mh_01.yaml --out build/sitl/euroc_mh_01
# The VIO is simulated from the ground truth with the default drift (about 1 % of distance);
# to replay a recorded estimate instead, set vio.recorded to a TUM file of it.
name: euroc_mh_01
camera_rate_hz: 20
dataset: ../datasets/euroc/MH_01_easy
replay:
  keyframe_every: 5
kidnaps:
  - {start_s: 60.0, end_s: 63.0}
  - {start_s: 105.0, end_s: 108.0}
  - {start_s: 150.0, end_s: 153.0}
