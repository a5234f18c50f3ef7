# Two flights in one room with a map file between them (#18). Flight 1 (0-20 s) builds the
# map: relocd writes each keyframe to out/map.relocd as it flies. Between the flights
# (20-23 s) relocd is off and the vehicle is carried; flight 2 starts a new relocd, which loads
# the map, with a VIO that re-initialised in a new frame. Its first revisit of a mapped place
# must put the output back in the map's frame (reset_counter step, STATUSTEXT "relocalized
# in map"), so that waypoints defined in flight 1's frame hold in flight 2.
#
#   relocd sitl missions/two_flights.yaml --out build/sitl/two_flights
name: two_flights
camera_rate_hz: 20
scene:
  room_size_m: [8.0, 6.0, 3.0]
  seed: 1
  boxes: 3
  pillars: 2
render:
  seed: 2
  noise_std_dn: 1.5
  exposure_jitter: 0.05
trajectory:
  waypoints:
    # flight 1: the west, then the east of the room
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}
    - {t_s: 4.0, position_m: [2.0, 1.8, 1.3], yaw_deg: 225}
    - {t_s: 8.0, position_m: [3.0, 1.5, 1.5], yaw_deg: 270}
    - {t_s: 12.0, position_m: [5.0, 2.0, 1.4], yaw_deg: 0}
    - {t_s: 16.0, position_m: [6.0, 3.5, 1.4], yaw_deg: 30}
    - {t_s: 20.0, position_m: [5.5, 4.5, 1.5], yaw_deg: 90}
    # carried between the flights, relocd off
    # flight 2: starts in the west, away from where flight 1 began, and flies east again
    - {t_s: 23.0, position_m: [2.6, 2.5, 1.4], yaw_deg: 200}
    - {t_s: 27.0, position_m: [2.2, 1.9, 1.3], yaw_deg: 230}
    - {t_s: 31.0, position_m: [3.1, 1.6, 1.5], yaw_deg: 265}
    - {t_s: 35.0, position_m: [5.1, 2.1, 1.4], yaw_deg: 5}
    - {t_s: 39.0, position_m: [6.0, 3.4, 1.4], yaw_deg: 35}
kidnaps:
  - {start_s: 20.0, end_s: 23.0, restart: true}
