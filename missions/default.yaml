# The built-in default mission: one minute in a virtual 8 x 6 x 3 m room with three kidnaps.
# Rendered by `relocd sitl render missions/default.yaml --out DIR` (textures from ./setup.sh).
#
# Areas: "west" (x < 4 m, the west and south walls) and "east" (x > 4 m, the east and north
# walls). World 0 flies the west; after kidnap 1, world 1 starts in the west (revisiting world 0)
# and moves east; after kidnap 2, world 2 flies only the east, which only world 1 has seen: the
# chained case; after kidnap 3, world 3 is back in the west (revisiting world 0).
name: default
camera_rate_hz: 20
scene:
  room_size_m: [8.0, 6.0, 3.0]
  seed: 1
  boxes: 3
  pillars: 2
render:
  seed: 1
  noise_std_dn: 1.5
  exposure_jitter: 0.05
trajectory:
  waypoints:
    # world 0: west
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}
    - {t_s: 4.0, position_m: [2.0, 1.8, 1.3], yaw_deg: 225}
    - {t_s: 8.0, position_m: [3.0, 1.5, 1.5], yaw_deg: 270}
    - {t_s: 12.0, position_m: [2.5, 4.2, 1.4], yaw_deg: 150}
    # kidnap 1: 14-16 s
    - {t_s: 16.0, position_m: [2.2, 2.8, 1.3], yaw_deg: 180}
    - {t_s: 20.0, position_m: [2.2, 2.0, 1.3], yaw_deg: 220}
    - {t_s: 24.0, position_m: [5.0, 2.0, 1.4], yaw_deg: 0}
    - {t_s: 28.0, position_m: [6.0, 3.5, 1.4], yaw_deg: 30}
    # kidnap 2: 30-32 s
    - {t_s: 32.0, position_m: [5.5, 2.2, 1.4], yaw_deg: 10}
    - {t_s: 36.0, position_m: [6.0, 3.2, 1.5], yaw_deg: 40}
    - {t_s: 40.0, position_m: [5.5, 4.5, 1.5], yaw_deg: 90}
    - {t_s: 44.0, position_m: [5.0, 4.5, 1.5], yaw_deg: 120}
    # kidnap 3: 45-47 s
    - {t_s: 47.0, position_m: [2.8, 1.6, 1.5], yaw_deg: 265}
    - {t_s: 52.0, position_m: [2.0, 2.5, 1.3], yaw_deg: 190}
    - {t_s: 60.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}
kidnaps:
  - {start_s: 14.0, end_s: 16.0}
  - {start_s: 30.0, end_s: 32.0}
  - {start_s: 45.0, end_s: 47.0}
